"""Bad options stop a command before it connects, imports torch, draws, trains or writes: numbers out of
range and unknown devices while the command line is parsed (exit 2, ``argument --name: ...``), files and
GPUs named by options before the first side effect (exit 2, ``farm CMD: error: ...``)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from app.cli.main import main


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["record", "--task", "grape", "--operator", "ana", "--seconds", "0"], "--seconds"),
        (["record", "--task", "grape", "--episodes", "0"], "--episodes"),
        (["record", "--task", "grape", "--max-seconds", "-2"], "--max-seconds"),
        (["train", "--variant", "farm", "--dataset", "ds", "--device", "gpu"], "--device"),
        (["train", "--variant", "farm", "--dataset", "ds", "--batch-size", "0"], "--batch-size"),
        (["train", "--variant", "farm", "--dataset", "ds", "--lr", "nan"], "--lr"),
        (["eval", "--checkpoint", "ck", "--task", "grape", "--rollouts", "0"], "--rollouts"),
        (["eval", "--checkpoint", "ck", "--task", "grape", "--max-seconds", "0"], "--max-seconds"),
        (["eval", "--checkpoint", "ck", "--task", "grape", "--device", "cuda:x"], "--device"),
        (["dataset", "build", "--variant", "farm", "--episodes", "eps", "--subsample", "0"], "--subsample"),
        (["calibrate", "width", "--steps", "1"], "--steps"),
        (["calibrate", "hand-eye", "--poses", "4"], "--poses"),
        (["calibrate", "tactile-reference", "--frames", "0"], "--frames"),
        (["doctor", "--timeout", "-1"], "--timeout"),
    ],
)
def test_numbers_out_of_range_are_refused_while_parsing(
    argv: list[str], option: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    if argv[0] in ("record", "train", "dataset"):
        argv = [*argv, "--out", str(out)]
    with pytest.raises(SystemExit) as refused:
        main(argv)
    assert refused.value.code == 2 and f"argument {option}" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_train_on_cuda_without_a_gpu_is_refused_before_the_output_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    rc = main(["train", "--variant", "farm", "--dataset", str(tmp_path / "ds"), "--out", str(out), "--device", "cuda"])
    assert rc == 2 and "no CUDA GPU" in capsys.readouterr().err
    assert not out.exists()


def test_export_with_a_verifier_that_is_not_there_writes_no_export(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "export"
    missing = str(tmp_path / "no-such-python")
    rc = main(
        ["dataset", "export-lerobot", "--dataset", str(tmp_path / "ds"), "--out", str(out), "--verify-with", missing]
    )
    assert rc == 2 and "--verify-with" in capsys.readouterr().err
    assert not out.exists()


def test_serve_refuses_a_missing_rig_file_and_a_bad_port_before_it_writes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    rc = main(["serve", "--rig", str(tmp_path / "lab.toml"), "--data-dir", str(data), "--no-login-token"])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    rc = main(["serve", "--port", "70000", "--data-dir", str(data), "--no-login-token"])
    err = capsys.readouterr().err
    assert rc == 2 and "port" in err and "Traceback" not in err
    assert not data.exists()  # no database, no token, no folder


def test_eval_does_not_overwrite_an_earlier_evaluation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    out.mkdir()
    (out / "summary.json").write_text('{"success_rate": 0.8}')
    rc = main(["eval", "--checkpoint", str(tmp_path / "ck"), "--task", "grape", "--out", str(out)])
    assert rc == 2 and "earlier evaluation" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == '{"success_rate": 0.8}'
    assert [p.name for p in out.iterdir()] == ["summary.json"]


def test_a_feats_device_torch_cannot_use_stops_serve_and_record_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.config import Settings

    monkeypatch.setenv("FARM_FEATS_DEVICE", " CPU ")
    assert Settings().feats_device == "cpu"  # spelled as farm_core reads it
    missing = f"cuda:{torch.cuda.device_count()}" if torch.cuda.is_available() else "cuda"
    monkeypatch.setenv("FARM_FEATS_DEVICE", missing)
    data, out = tmp_path / "data", tmp_path / "episodes"
    assert main(["serve", "--data-dir", str(data), "--no-login-token"]) == 2
    assert "CUDA GPU" in capsys.readouterr().err and not data.exists()
    assert main(["record", "--task", "grape", "--out", str(out)]) == 2
    assert "CUDA GPU" in capsys.readouterr().err and not out.exists()
    monkeypatch.setenv("FARM_FEATS_DEVICE", "tpu")
    assert main(["token", "list"]) == 2
    err = capsys.readouterr().err
    assert "feats_device" in err and "Traceback" not in err


def test_force_estimate_reads_a_missing_reference_before_the_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], gelsight_fixtures: Path
) -> None:
    image = str(gelsight_fixtures / "cuboid_10-2-284.png")
    out = tmp_path / "picture.png"
    rc = main(["force", "estimate", "--image", image, "--reference", str(tmp_path / "gone.png"), "--out", str(out)])
    assert rc == 2 and "gone.png" in capsys.readouterr().err
    assert not out.exists()
