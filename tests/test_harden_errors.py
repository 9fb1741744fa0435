"""One line naming the file and the cause, never a traceback, never wrong output written as
success (issue 9): convert and CLI arguments, forged metadata, output paths checked before any
work, train arguments, broken checkpoints, duplicate overrides, symlinks and file modes."""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
from pathlib import Path

import pytest
from conftest import RULES, assert_one_line_error, run_app
from forge import forged_copy


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def one_line(res, code: int = 1, *needles: str) -> None:
    assert res.returncode == code, (res.returncode, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert_one_line_error(res.stderr, *needles)


# --- convert ------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["inf", "nan", "0", "-5", "1e30", "9999-01-01T00:00:00"])
def test_bad_start_time(sample_hdf5, tmp_path: Path, value: str) -> None:
    res = run_app("convert", sample_hdf5.root, "--out", tmp_path / "out", "--start-time", value)
    one_line(res, 1, "--start-time")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("task", ["c" * 300, "cabinet\n", "cab/inet", "../x"])
def test_bad_task(sample_hdf5, tmp_path: Path, task: str) -> None:
    res = run_app("convert", sample_hdf5.root, "--out", tmp_path / "out", "--task", task)
    one_line(res, 1, "bad task id")
    assert not list(tmp_path.rglob("*.mcap"))


def test_a_folder_named_like_an_episode(sample_hdf5, tmp_path: Path) -> None:
    src = tmp_path / "aloha_mobile_cabinet"
    src.mkdir()
    shutil.copy(sample_hdf5.root / "episode_0.hdf5", src / "episode_0.hdf5")
    (src / "episode_4.hdf5").mkdir()
    one_line(run_app("convert", src, "--out", tmp_path / "out"), 1, "episode_4.hdf5", "is a folder")


def test_path_inferred_task_is_never_cut_at_a_space(sample_hdf5, tmp_path: Path) -> None:
    src = tmp_path / "aloha_mobile_cabinet 2"
    src.mkdir()
    shutil.copy(sample_hdf5.root / "episode_0.hdf5", src / "episode_0.hdf5")
    one_line(run_app("convert", src, "--out", tmp_path / "out"), 1, "cannot infer the task")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (("convert", "SRC"), "Missing option '--out'"),
        (("convert", "SRC", "--out", "OUT", "--workers", "two"), "--workers"),
        (("annotate", "SRC"), "Missing option '--rules'"),
        (("nosuchverb",), "No such command"),
        (("train", "--epochs", "x"), "--epochs"),
    ],
)
def test_usage_errors_are_one_line_exit_2(sample_hdf5, tmp_path: Path, args: tuple[str, ...], needle: str) -> None:
    args = tuple(str(sample_hdf5.root) if a == "SRC" else str(tmp_path / "o") if a == "OUT" else a for a in args)
    one_line(run_app(*args), 2, needle)


# --- forged or third-party MCAP metadata ---------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("start_time_ns", "-5"),
        ("start_time_ns", '"soon"'),
        ("frame_count", "150.5"),
        ("derived", "[1, 2]"),
        ("cameras", '"cam_high"'),
        ("joint_names", '["a", "b", "c", "d", "e"]'),
        ("source_episode", "true"),
        ("image_size", "[480]"),
        ("frame_count", "not json"),
    ],
)
def test_forged_metadata_is_one_line(converted_hdf5: Path, tmp_path: Path, field: str, value: str) -> None:
    f = forged_copy(converted_hdf5 / "episode_0.mcap", tmp_path / "episode_0.mcap", **{field: value})
    one_line(run_app("inspect", f), 1, "episode_0.mcap", f"field {field}")


def test_nan_segment_in_training_data(converted_hdf5: Path, tmp_path: Path) -> None:
    from mcaptools import contract
    from mcaptools.episode.rewrite import replace_channels

    f = tmp_path / "data" / "episode_0.mcap"
    f.parent.mkdir()
    shutil.copy(converted_hdf5 / "episode_0.mcap", f)
    seg = '{"start_frame": NaN, "end_frame": 100, "start_source": "x", "end_source": "y"}'
    replace_channels(f, drop_topics=[], drop_metadata=[], metadata={contract.ANNOTATION_METADATA: {"segment": seg}})
    res = run_app("train", "--data", f.parent, "--run-dir", tmp_path / "run", "--backbone", "tiny", "--weights", "none")
    one_line(res, 1, "episode_0.mcap", "segment")


# --- annotate: output paths before any work; overrides; symlinks and modes -----------------------


@pytest.mark.parametrize("what", ["report-folder", "report-no-parent", "plot-file"])
def test_output_paths_are_checked_before_annotating(converted_copy: Path, tmp_path: Path, what: str) -> None:
    before = {p.name: sha(p) for p in converted_copy.glob("*.mcap")}
    (tmp_path / "afile").write_text("")
    extra = {
        "report-folder": ("--report", tmp_path),
        "report-no-parent": ("--report", tmp_path / "missing" / "r.csv"),
        "plot-file": ("--plot", tmp_path / "afile"),
    }[what]
    res = run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml", *extra)
    one_line(res, 1, extra[0])
    assert {p.name: sha(p) for p in converted_copy.glob("*.mcap")} == before


def test_duplicate_override_entries_name_both(converted_copy: Path, tmp_path: Path) -> None:
    ov = tmp_path / "ov.toml"
    ov.write_text(
        'task = "cabinet"\n'
        '[[episode]]\nepisode = 0\nend_frame = 120\nreason = "a"\n'
        '[[episode]]\nfile = "episode_0.mcap"\nend_frame = 130\nreason = "b"\n'
    )
    before = sha(converted_copy / "episode_0.mcap")
    res = run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml", "--overrides", ov)
    one_line(res, 1, "episode[0]", "episode[1]", "both override episode_0.mcap")
    assert sha(converted_copy / "episode_0.mcap") == before


def test_annotate_through_a_symlink_rewrites_the_target_and_keeps_the_mode(
    converted_copy: Path, tmp_path: Path
) -> None:
    target = converted_copy / "episode_0.mcap"
    os.chmod(target, 0o444)
    link_dir = tmp_path / "links"
    link_dir.mkdir()
    (link_dir / "episode_0.mcap").symlink_to(target)
    res = run_app("annotate", link_dir / "episode_0.mcap", "--rules", RULES / "cabinet.toml")
    assert res.returncode == 0, res.stderr
    assert (link_dir / "episode_0.mcap").is_symlink()
    assert stat.S_IMODE(target.stat().st_mode) == 0o444
    res = run_app("inspect", target, "--json")
    assert '"annotated": true' in res.stdout


# --- rules numbers -------------------------------------------------------------------------------


def rules_text(leaf_extra: str = "", start_extra: str = "", end_extra: str = "") -> str:
    return (
        'task = "cabinet"\n[start]\n'
        f'when = {{ signal = "base.linear", op = ">", value = 0.2{leaf_extra} }}\nat = "first"\n{start_extra}\n'
        '[end]\nwhen = { signal = "left_gripper.position", op = "<", value = 0.5 }\n'
        f'at = "first_after_start"\n{end_extra}\n'
    )


@pytest.mark.parametrize(
    "text, needle",
    [
        (rules_text(leaf_extra=", smooth_frames = 1000000001"), "smooth_frames"),
        (rules_text(leaf_extra=", smooth_frames = 9223372036854775807"), "smooth_frames"),
        (rules_text(leaf_extra=", value = 1e300".replace(", value", ", abs = false, reduce")), None),
        (rules_text(start_extra="hold_s = 1e308"), "hold_s"),
        (rules_text(start_extra="offset_s = -1e308"), "offset_s"),
        (rules_text(start_extra="hold_frames = 99999999999999999999999"), "hold_frames"),
        (rules_text(end_extra="min_duration_s = 1e308"), "min_duration_s"),
    ],
)
def test_rules_numbers_out_of_range(tmp_path: Path, text: str, needle: str | None) -> None:
    f = tmp_path / "r.toml"
    f.write_text(text)
    res = run_app("rules", "check", f)
    if needle is None:  # a wrong type: still one line
        one_line(res, 1)
        return
    one_line(res, 1, needle, "out of range")


def test_override_seconds_out_of_range(converted_copy: Path, tmp_path: Path) -> None:
    ov = tmp_path / "ov.toml"
    ov.write_text('task = "cabinet"\n[[episode]]\nepisode = 0\nend_s = 1e308\nreason = "a"\n')
    one_line(
        run_app("annotate", converted_copy, "--rules", RULES / "cabinet.toml", "--overrides", ov, "--dry-run"),
        1,
        "end_s",
        "beyond any recording",
    )


def test_deeply_nested_not(tmp_path: Path) -> None:
    leaf = '{ signal = "left_gripper.position", op = ">", value = 0.5 }'
    deep = "{ not = " * 2000 + leaf + " }" * 2000
    f = tmp_path / "r.toml"
    f.write_text(f'task = "cabinet"\n[start]\nat = "first"\nwhen = {deep}\n[end]\nat = "first"\nwhen = {leaf}\n')
    one_line(run_app("rules", "check", f), 1, "nested deeper")
    dotted = "when" + ".not" * 2000 + '.signal = "left_gripper.position"'
    f.write_text(f'task = "cabinet"\n[start]\nat = "first"\n{dotted}\n')
    one_line(run_app("rules", "check", f), 1, "nested deeper")


# --- train / evaluate / predict ------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, needle",
    [
        (("--lr", "nan"), "--lr"),
        (("--batch-size", "0"), "--batch-size"),
        (("--input-size", "100000"), "input size"),
        (("--dropout", "2"), "dropout"),
        (("--feature-noise", "-1"), "--feature-noise"),
        (("--feature-shift", "inf"), "--feature-shift"),
        (("--view-dropout", "1"), "--view-dropout"),
        (("--frame-augment", "17"), "--frame-augment"),
        (("--epochs", "0"), "--epochs"),
        (("--cameras", "cam_high,cam_high"), "cam_high given twice"),
    ],
)
def test_train_arguments_are_checked_before_anything_is_written(
    tmp_path: Path, args: tuple[str, ...], needle: str
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    res = run_app(
        "train", "--data", data, "--run-dir", tmp_path / "run", "--backbone", "tiny", "--weights", "none", *args
    )
    one_line(res, 1, needle)
    assert not (tmp_path / "run").exists()


def test_short_weights_error(small: Path, tmp_path: Path) -> None:
    data = small
    (tmp_path / "garbage.pt").write_bytes(b"PK\x03\x04" + os.urandom(3000))
    res = run_app(
        "train",
        "--data",
        data,
        "--run-dir",
        tmp_path / "run",
        "--backbone",
        "tiny",
        "--weights",
        tmp_path / "garbage.pt",
        "--cache-dir",
        tmp_path / "cache",
        "--num-workers",
        "0",
    )
    one_line(res, 1, "garbage.pt", "not a readable state-dict file")
    assert len(res.stderr) < 400


def test_evaluate_out_at_a_file_fails_before_work(tiny_run, tmp_path: Path) -> None:
    run_dir = tiny_run
    (tmp_path / "afile").write_text("mine")
    one_line(run_app("evaluate", run_dir, "--out", tmp_path / "afile"), 1, "--out", "not a folder")
    assert (tmp_path / "afile").read_text() == "mine"


def _copy_run(run_dir: Path, dst: Path) -> Path:
    shutil.copytree(run_dir, dst, symlinks=True)
    return dst


def test_nan_checkpoint_predicts_nothing(tiny_run, converted_copy: Path, tmp_path: Path) -> None:
    import torch

    from progress_model import runs as ck

    run = _copy_run(tiny_run, tmp_path / "run")
    ckpt = ck.load_checkpoint(run / "best.pt")
    for v in ckpt["model"].values():
        if v.is_floating_point():
            v.fill_(float("nan"))
    ck.save_checkpoint(run / "best.pt", {k: v for k, v in ckpt.items() if k not in ("format", "version")})
    f = converted_copy / "episode_0.mcap"
    before = sha(f)
    one_line(run_app("predict", run, f), 1, "episode_0.mcap", "non-finite progress")
    assert sha(f) == before
    assert torch.isnan(next(iter(ck.load_checkpoint(run / "best.pt")["model"].values()))).all()


def test_checkpoint_with_a_huge_input_size(tiny_run, converted_copy: Path, tmp_path: Path) -> None:
    from progress_model import runs as ck

    run = _copy_run(tiny_run, tmp_path / "run")
    ckpt = ck.load_checkpoint(run / "best.pt")
    ckpt["model_config"]["input_size"] = 1e9
    ck.save_checkpoint(run / "best.pt", {k: v for k, v in ckpt.items() if k not in ("format", "version")})
    one_line(run_app("predict", run, converted_copy / "episode_0.mcap"), 1, "best.pt", "input size")


def test_best_pt_a_folder_is_an_error(tiny_run, converted_copy: Path, tmp_path: Path) -> None:
    run = _copy_run(tiny_run, tmp_path / "run")
    (run / "best.pt").unlink()
    (run / "best.pt").mkdir()
    one_line(run_app("predict", run, converted_copy / "episode_0.mcap"), 1, "best.pt", "not a regular file")


def test_undecodable_jpeg_names_file_camera_and_frame(tiny_run, converted_copy: Path) -> None:
    from mcaptools.episode.reader import EpisodeReader

    f = converted_copy / "episode_0.mcap"
    data = bytearray(f.read_bytes())
    with EpisodeReader(f) as r:  # a frame whose JPEG occurs once in the file (early frames repeat)
        k, jpeg = next(
            (k, j) for k in range(40, r.info.frame_count) if data.count(j := bytes(r.jpeg("cam_high", k))) == 1
        )
    at = data.find(jpeg)
    data[at : at + len(jpeg)] = b"\x00" * len(jpeg)
    f.write_bytes(data)
    before = sha(f)
    one_line(run_app("predict", tiny_run, f), 1, "episode_0.mcap", f"cam_high frame {k}", "undecodable")
    assert sha(f) == before
