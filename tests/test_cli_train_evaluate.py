"""``pcreg evaluate`` and ``pcreg train``: tables, JSON, loadable folders, one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pcreg import cli


def run(*args):
    return subprocess.run([sys.executable, "-m", "pcreg", *args], capture_output=True, text=True, timeout=300)


def test_help_lists_methods_and_specs():
    for command in ("evaluate", "train"):
        proc = run(command, "--help")
        assert proc.returncode == 0 and f"usage: pcreg {command}" in proc.stdout
        assert "synthetic:N[:seed]" in proc.stdout and "3dmatch:ROOT[:benchmark]" in proc.stdout
    assert "mtpcr-icp" in run("evaluate", "--help").stdout and "mtpcr-vote" in run("evaluate", "--help").stdout


def test_evaluate_icp_on_lidar_prints_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "report.json"
    code = cli.main(["evaluate", "--method", "icp", "--data", "lidar", "--voxel-size", "0.5", "--json", str(out), "-q"])
    assert code == 0
    text = capsys.readouterr().out
    assert "| RR (RRE<15deg,RTE<0.3)" in text and "| 100.0 % |" in text and f"wrote {out}" in text
    data = json.loads(out.read_text())
    assert data["method"] == "icp" and data["summary"]["num_pairs"] == 1
    assert data["records"][0]["success"] == {"RRE<15deg,RTE<0.3": True}


def test_evaluate_several_specs_and_a_protocol(tmp_path, capsys):
    from pcreg.data import sample_path

    src = sample_path("lidar_pair", "source.ply")
    code = cli.main(["evaluate", "--method", "icp", "--data", "lidar", "--data", f"scans:1:{src}",
                     "--voxel-size", "0.5", "--protocol", "kitti", "-q", "--json", str(tmp_path / "r.json")])
    assert code == 0
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["summary"]["num_pairs"] == 2 and list(data["summary"]["protocols"]) == ["kitti"]
    assert data["records"][1]["name"].startswith("source:")


def test_load_data_specs():
    assert len(cli.load_data(["synthetic:3:7"])) == 3
    assert len(cli.load_data(["lidar", "synthetic:2"])) == 3


@pytest.mark.parametrize(
    "args, message",
    [
        (["evaluate", "--method", "icp", "--data", "magic:3"], "unknown --data spec 'magic:3'"),
        (["evaluate", "--method", "icp", "--data", "synthetic:x"], "N must be an integer"),
        (["evaluate", "--method", "icp", "--data", "scans:2:/no/such.ply"], "does not exist"),
        (["evaluate", "--method", "icp", "--data", "3dmatch:/no/such/root"], "does not exist"),
        (["evaluate", "--method", "icp", "--data", "eth:/no/such/root"], "--data eth:/no/such/root"),
        (["evaluate", "--method", "icp", "--data", "lidar", "--protocol", "3dmatch", "-q"], "extras['info']"),
        (["evaluate", "--method", "icp", "--data", "lidar", "--weights", "w"], "--weights is for the learned"),
        (["evaluate", "--method", "mtpcr", "--data", "lidar", "--weights", "/no/such/folder"], "--weights"),
        (["train", "--data", "lidar", "--out", "x", "--resume"], "--resume needs --checkpoint-dir"),
        (["train", "--data", "lidar", "--out", "x", "--config", "huge"], "unknown --config 'huge'"),
    ],
)
def test_errors_are_one_line_with_exit_code_2(args, message, capsys):
    assert cli.main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"pcreg {args[0]}: error:") and message in lines[0], captured.err


def test_bad_arguments_exit_2():
    proc = run("evaluate", "--method", "magic", "--data", "lidar")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--data", "lidar", "--out", "x", "--epochs", "-1"])
    assert exc.value.code == 2


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")  # ICP from an untrained model's poses
def test_train_writes_a_loadable_folder_that_evaluate_uses(tmp_path, capsys):
    from pcreg.registration import MTPCRRegistrator, load

    out = tmp_path / "model"
    code = cli.main(["train", "--data", "synthetic:1", "--max-points", "300", "--epochs", "0", "--out", str(out),
                     "--device", "cpu", "-q"])
    assert code == 0 and f"wrote {out}" in capsys.readouterr().out
    reg = load(out)
    assert isinstance(reg, MTPCRRegistrator) and reg.config == {"preset": "cpu-small", "max_points": 300}
    code = cli.main(["evaluate", "--method", "mtpcr", "--weights", str(out), "--data", "synthetic:1",
                     "--voxel-size", "0.025", "-q", "--json", str(tmp_path / "r.json")])
    assert code == 0
    record = json.loads((tmp_path / "r.json").read_text())["records"][0]
    assert record["num_coarse_correspondences"] > 0 and record["patch_inlier_ratio"] is not None
    code = cli.main(["evaluate", "--method", "mtpcr-vote", "--weights", str(out), "--data", "synthetic:1",
                     "--voxel-size", "0.025", "-q", "--json", str(tmp_path / "v.json")])
    assert code == 0
    record = json.loads((tmp_path / "v.json").read_text())["records"][0]
    assert record["num_coarse_correspondences"] > 0  # the chosen view's MT-PCR correspondences are scored


@pytest.mark.slow
def test_train_one_epoch_then_evaluate_mtpcr_icp(tmp_path, capsys):
    out = tmp_path / "model"
    code = cli.main(["train", "--data", "synthetic:1", "--max-points", "300", "--epochs", "1",
                     "--max-steps-per-epoch", "1", "--out", str(out), "--checkpoint-dir", str(tmp_path / "ckpt"),
                     "--device", "cpu", "-q"])
    assert code == 0
    text = capsys.readouterr().out
    assert "epoch" in text.splitlines()[0] and f"wrote {out}" in text
    code = cli.main(["evaluate", "--method", "mtpcr-icp", "--weights", str(out), "--data", "synthetic:1",
                     "--voxel-size", "0.025", "-q"])
    assert code == 0 and "IR@250" in capsys.readouterr().out
