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


def _fake_3dmatch(root):
    """A raw 3DMatch benchmark: two scenes, identity ground truth, the same 300 points in every fragment."""
    import numpy as np

    from pcreg.io import write_points

    def block(i, j, M):
        return f"{i} {j} 4\n" + "\n".join(" ".join(f"{v:.17g}" for v in row) for row in M) + "\n"

    pts = np.random.default_rng(0).uniform(-1, 1, (300, 3))
    for scene, ids in {"7-scenes-redkitchen": [(0, 1), (0, 2), (1, 3)], "sun3d-home_at": [(0, 2)]}.items():
        d = root / "3DMatch" / scene
        d.mkdir(parents=True)
        (d / "gt.log").write_text("".join(block(i, j, np.eye(4)) for i, j in ids))
        (d / "gt.info").write_text("".join(block(i, j, 1000 * np.eye(6)) for i, j in ids))
        for k in sorted({k for ij in ids for k in ij}):
            write_points(root / "fragments" / scene / f"cloud_bin_{k}.ply", pts)
    return root


@pytest.mark.filterwarnings("ignore:pair_list=:UserWarning")  # the fake benchmark is smaller than the real one
def test_evaluate_convention_flag(tmp_path, capsys):
    root = _fake_3dmatch(tmp_path / "3dmatch")
    out = tmp_path / "mtpcr.json"
    code = cli.main(["evaluate", "--method", "icp", "--data", f"3dmatch:{root}", "--voxel-size", "0.1",
                     "--convention", "mtpcr", "-q", "--json", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "| convention" in text and "mtpcr: MT-PCR's evaluator" in text and "FMR: IR > 0.1" in text
    assert "pair list mtpcr, non-consecutive" in text and "IR / FMR (all confident correspondences)" in text
    data = json.loads(out.read_text())
    assert [r["name"] for r in data["records"]] == ["sun3d-home_at:0-2"]
    st = data["settings"]
    assert st["convention"] == "mtpcr" and st["pair_list"] == "mtpcr" and st["fmr_threshold"] == 0.1
    assert st["protocols"] == ["3dmatch"] and data["summary"]["protocols"]["3dmatch"]["recall"] == 1.0
    # cast: 8-scene list; --fmr-threshold overrides; several specs each get the pair list
    code = cli.main(["evaluate", "--method", "icp", "--data", f"3dmatch:{root}", "--data", f"3dmatch:{root}",
                     "--voxel-size", "0.1", "--convention", "cast", "--fmr-threshold", "0.2", "-q",
                     "--json", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["summary"]["num_pairs"] == 6 and data["settings"]["convention"] == "cast"
    assert data["settings"]["fmr_threshold"] == 0.2


def test_evaluate_help_lists_every_convention():
    from pcreg.registration.evaluation import EVALUATION_CONVENTIONS

    text = " ".join(run("evaluate", "--help").stdout.split())
    assert "--convention" in text and "--fmr-threshold" in text
    assert all(f"{name} (FMR" in text for name in EVALUATION_CONVENTIONS)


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
        (["evaluate", "--method", "icp", "--data", "lidar", "--convention", "geo"],
         "unknown --convention 'geo'; choose one of cast, mtpcr"),
        (["evaluate", "--method", "icp", "--data", "lidar", "--fmr-threshold", "2", "-q"], "fmr_threshold"),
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
    from pcreg.models import MTPCRConfig
    from pcreg.training import TrainingRecipe

    assert isinstance(reg, MTPCRRegistrator)
    assert reg.config == MTPCRConfig.preset("cpu-small", backbone__max_points=300)
    assert reg.recipe == TrainingRecipe.preset("cpu-small", epochs=0)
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
    # no --voxel-size: each synthetic pair is registered at its own voxel, as train scales it
    code = cli.main(["evaluate", "--method", "mtpcr", "--weights", str(out), "--data", "synthetic:4:5", "-q",
                     "--json", str(tmp_path / "own.json")])
    records = json.loads((tmp_path / "own.json").read_text())["records"]
    assert code == 0 and [r["error"] for r in records] == [None] * 4
    assert [r["voxel_size"] for r in records] == [0.025] * 4


def test_train_takes_a_recipe_and_a_config_file(tmp_path, capsys):
    from pcreg.models import MTPCRConfig
    from pcreg.registration import load

    config = tmp_path / "config.json"
    config.write_text(json.dumps({"preset": "cpu-small", "coarse": {"num_blocks": 1, "orders": ["z"]}}))
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"preset": "3dmatch", "epochs": 0}))
    out = tmp_path / "model"
    code = cli.main(["train", "--data", "synthetic:1", "--config", str(config), "--recipe", str(recipe),
                     "--augmentation", "none", "--max-points", "300", "--out", str(out), "--device", "cpu", "-q"])
    assert code == 0
    reg = load(out)
    assert reg.config == MTPCRConfig.preset("cpu-small", coarse__num_blocks=1, coarse__orders=("z",),
                                            backbone__max_points=300)
    assert reg.recipe.epochs == 0 and reg.recipe.lr_step_iterations == 5000 and reg.recipe.augmentation is None
    assert cli.main(["train", "--data", "lidar", "--out", "x", "--recipe", "fast"]) == 2
    assert "unknown --recipe 'fast'" in capsys.readouterr().err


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
