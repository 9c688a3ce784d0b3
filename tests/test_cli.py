"""The pcreg command line: every command has --help, register works on files, errors are one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pcreg import cli
from pcreg.data import sample_path


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "pcreg", *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def test_version_and_help():
    proc = run("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("pcreg ")
    for command in ([], ["register"], ["demo"], ["bench"]):
        proc = run(*command, "--help")
        assert proc.returncode == 0 and "usage: pcreg" in proc.stdout, command


def test_register_icp_writes_matrix_and_picture(tmp_path):
    out, png = tmp_path / "T.txt", tmp_path / "pair.png"
    code = cli.main(["register", str(sample_path("lidar_pair", "source.ply")), str(sample_path("lidar_pair", "target.ply")),
                     "--method", "icp", "--voxel-size", "0.5", "-o", str(out), "--png", str(png)])
    assert code == 0
    from pcreg.io import read_transform
    from pcreg.metrics import translation_error

    T = read_transform(out)
    T_gt = read_transform(sample_path("lidar_pair", "T_target_source.txt"))
    assert translation_error(T, T_gt) < 0.1
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_register_prints_matrix_fitness_timings(capsys):
    cli.main(["register", str(sample_path("lidar_pair", "source.ply")), str(sample_path("lidar_pair", "target.ply")),
              "--method", "icp", "--voxel-size", "0.5"])
    out = capsys.readouterr().out.splitlines()
    assert len(out[0].split()) == 4 and out[3].split()[-1] == "1.000000000"
    assert out[4].startswith("fitness") and out[5].startswith("timings:")


@pytest.mark.parametrize(
    "args, message",
    [
        (["register", "missing.ply", "missing.ply"], "does not exist"),
        (["register", "{src}", "{bad}"], "unknown point cloud extension"),
        (["register", "{src}", "{src}", "--init", "{T}"], "init"),
    ],
)
def test_register_errors_are_one_line_with_exit_code_2(tmp_path, args, message):
    (tmp_path / "cloud.abc").write_text("1 2 3\n")
    (tmp_path / "T.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    fill = {"src": str(sample_path("lidar_pair", "source.ply")), "bad": str(tmp_path / "cloud.abc"), "T": str(tmp_path / "T.txt")}
    proc = run(*[a.format(**fill) for a in args])
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pcreg register: error:") and message in lines[0], proc.stderr


def test_bad_arguments_exit_2():
    assert run("register", "a", "b", "--method", "magic").returncode == 2
    assert run("register", "a", "b", "--voxel-size", "-1").returncode == 2
    assert run().returncode == 2


def test_bench_lists_and_rejects_unknown(capsys):
    assert cli.main(["bench"]) == 0
    assert "serialization" in capsys.readouterr().out
    assert cli.main(["bench", "nope"]) == 2
    assert "unknown benchmark 'nope'" in capsys.readouterr().err


def test_one_method_table_for_register_and_evaluate():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    for command in ("register", "evaluate"):
        method = next(a for a in sub.choices[command]._actions if a.dest == "method")
        assert list(method.choices) == list(cli.METHODS), command
    assert {k for k, m in cli.METHODS.items() if m.learned} == {"mtpcr", "mtpcr-icp", "mtpcr-vote"}


def test_register_runs_mtpcr_icp_with_the_shipped_weights(tmp_path, capsys):
    from pcreg.io import read_transform
    from pcreg.metrics import rotation_error, translation_error

    out = tmp_path / "T.txt"
    code = cli.main(["register", str(sample_path("lidar_pair", "source.ply")),
                     str(sample_path("lidar_pair", "target.ply")), "--method", "mtpcr-icp", "-o", str(out)])
    assert code == 0
    T, T_gt = read_transform(out), read_transform(sample_path("lidar_pair", "T_target_source.txt"))
    assert rotation_error(T, T_gt) < 2.0 and translation_error(T, T_gt) < 0.3
    assert "mtpcr" in capsys.readouterr().out  # the pipeline's stage timings


def test_mtpcr_methods_use_the_recommended_weights_or_a_shipped_name():
    from pcreg.registration.learned import PRETRAINED, RECOMMENDED

    assert cli.build_registrator("mtpcr").weights == RECOMMENDED
    for name in PRETRAINED:
        steps = dict(cli.build_registrator("mtpcr-icp", weights=name).steps)
        assert steps["mtpcr"].weights == name


@pytest.mark.parametrize("args, message", [
    (["--method", "icp", "--weights", "w"], "--weights is for the learned methods (mtpcr, mtpcr-icp, mtpcr-vote)"),
    (["--method", "mtpcr", "--weights", "no-such-folder"], "--weights no-such-folder: does not exist"),
])
def test_register_weights_errors(args, message):
    src = str(sample_path("lidar_pair", "source.ply"))
    proc = run("register", src, src, *args)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")
def test_register_many_pairs_from_a_manifest_goes_on_past_a_bad_pair(tmp_path, capsys):
    import csv

    from pcreg.data import load_lidar_pair
    from pcreg.io import write_points
    from pcreg.metrics import translation_error

    pair = load_lidar_pair()
    write_points(tmp_path / "s.ply", pair.source[::4])
    write_points(tmp_path / "t.ply", pair.target[::4])
    (tmp_path / "broken.ply").write_text("not a cloud\n")
    (tmp_path / "m.csv").write_text("source,target,voxel_size\ns.ply,t.ply,0.5\nbroken.ply,t.ply,\ns.ply,t.ply,\n")
    out = tmp_path / "T.csv"
    code = cli.main(["register", "--pairs", str(tmp_path / "m.csv"), "--method", "icp", "--voxel-size", "0.4",
                     "-o", str(out), "--quiet"])
    assert code == 1 and "registered 2 of 3 pairs (1 failed)" in capsys.readouterr().out
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == list(cli.TRANSFORM_COLUMNS) and len(rows) == 3
    assert [r["voxel_size"] for r in rows] == ["0.5", "0.4", "0.4"]
    assert rows[1]["error"].startswith("ValueError:") and "broken.ply" in rows[1]["error"] and rows[1]["t00"] == ""
    for r in (rows[0], rows[2]):
        T = np.array([[float(r[f"t{i}{j}"]) for j in range(4)] for i in range(4)])
        assert r["error"] == "" and translation_error(T, pair.T_target_source) < 0.2


@pytest.mark.parametrize("extra, message", [
    (["a.ply", "b.ply"], "SOURCE/TARGET cannot be combined with --pairs"),
    ([], "--pairs needs -o/--output"),
])
def test_register_pairs_bad_usage(tmp_path, extra, message):
    (tmp_path / "m.csv").write_text("source,target\n")
    args = ["register", *extra, "--pairs", str(tmp_path / "m.csv")]
    if extra:
        args += ["-o", str(tmp_path / "T.csv")]
    proc = run(*args)
    assert proc.returncode == 2 and message in proc.stderr and not (tmp_path / "T.csv").exists()
    proc = run("register", "--pairs", str(tmp_path / "m.csv"), "-o", str(tmp_path / "T.csv"))
    assert proc.returncode == 2 and "lists no pairs" in proc.stderr
    assert run("register").returncode == 2


def test_build_registrator_bad_inputs():
    with pytest.raises(cli._Failure, match="unknown method 'magic'; choose one of fpfh-ransac"):
        cli.build_registrator("magic")
    with pytest.raises(cli._Failure, match="--weights is for the learned methods"):
        cli.build_registrator("fpfh-ransac", weights="w")
    assert cli.build_registrator("icp", None).voxel_size == "auto"
    for method in cli.METHODS:  # every method, and every step of it, estimates the voxel per pair by default
        params = cli.build_registrator(method).get_params(deep=True)
        voxels = {k: v for k, v in params.items() if k.split("__")[-1] == "voxel_size" and "config__" not in k}
        assert voxels and set(voxels.values()) == {"auto"}, (method, voxels)


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")
def test_register_many_pairs_in_two_processes_gives_the_rows_of_one(tmp_path):
    import csv

    from pcreg.data import load_lidar_pair
    from pcreg.io import write_points

    pair = load_lidar_pair()
    write_points(tmp_path / "s.ply", pair.source[::8])
    write_points(tmp_path / "t.ply", pair.target[::8])
    (tmp_path / "broken.ply").write_text("not a cloud\n")
    (tmp_path / "m.csv").write_text("source,target\ns.ply,t.ply\nbroken.ply,t.ply\nt.ply,s.ply\n")
    rows = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"T{jobs}.csv"
        proc = run("register", "--pairs", str(tmp_path / "m.csv"), "--method", "fpfh-ransac", "--jobs", jobs,
                   "-o", str(out), "--quiet")
        assert proc.returncode == 1 and "registered 2 of 3 pairs (1 failed)" in proc.stdout, proc.stderr[-2000:]
        rows[jobs] = [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(out.open())]
    assert rows["1"] == rows["2"]
    assert rows["1"][1]["error"].startswith("ValueError:") and rows["1"][0]["t00"] != ""


@pytest.mark.parametrize("args, message", [
    (["--jobs", "0", "--pairs", "m.csv", "-o", "x.csv"], "--jobs must be -1 (every core) or >= 1, got 0"),
    (["SRC", "SRC", "--jobs", "2"], "--jobs is for --pairs"),
])
def test_register_jobs_errors(args, message, tmp_path):
    src = str(sample_path("lidar_pair", "source.ply"))
    (tmp_path / "m.csv").write_text(f"source,target\n{src},{src}\n")
    args = [src if a == "SRC" else str(tmp_path / a) if a.endswith(".csv") else a for a in args]
    proc = run("register", *args)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
