"""`python -m progress_model VERB …`: the progress-model verbs without the main mcapprog app."""

from progress_model.cli import make_app

if __name__ == "__main__":
    make_app()(prog_name="python -m progress_model")
