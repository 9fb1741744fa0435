"""The multiview progress model: dataset, model, feature cache, training, evaluation, prediction (docs/model.md)."""
