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
