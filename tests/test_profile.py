"""warpshape-profile: runs on a tiny mesh, writes the documented JSON records, rejects bad arguments.

No timing is asserted: the figures depend on the machine and its load.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

KEYS = {"op", "backend", "device", "shape", "median_ms", "p10_ms", "p90_ms"}


def _run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "warpshape.cli.profile", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_cli_tiny_run_writes_records(tmp_path, capsys):
    from warpshape.cli.profile import main  # in-process; the last test starts the program itself

    out = tmp_path / "profile.json"
    assert main(["--vertices", "600", "--batch-size", "2", "--repeat", "1", "--train-step", "--json", str(out)]) == 0
    stdout = capsys.readouterr().out
    records = json.loads(out.read_text())
    assert isinstance(records, list) and records
    for r in records:
        assert set(r) == KEYS
        assert isinstance(r["op"], str) and isinstance(r["backend"], str) and r["device"] == "cpu"
        assert isinstance(r["shape"], dict) and r["shape"]["B"] == 2
        assert 0 <= r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]
    for op in ("spiral gather fwd", "spiral gather bwd", "pool D (down)", "pool U (up)", "edge covariance",
               "svd rotations", "rhs assembly", "cg iteration", "arap step (1 iteration)"):
        assert {"warp", "torch", "numpy"} <= {r["backend"] for r in records if r["op"] == op}, op
    for part in ("data", "forward", "arap", "backward", "optimizer", "total"):
        assert {"warp", "torch"} <= {r["backend"] for r in records if r["op"] == f"train step: {part}"}, part
    assert "x warp" in stdout and "first call" in stdout


@pytest.mark.parametrize("args", [["--batch-size", "0"], ["--batch", "2"], ["--vertices", "abc"], ["--device", "tpu"], ["--bogus"],
                                  ["--json", f"{__file__}/out.json"]])  # under a file: refused even for root
def test_cli_bad_args_exit_2_in_one_line(args, capsys):
    from warpshape.cli.profile import main  # in-process, as above

    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("warpshape-profile: error:")


def test_a_bad_argument_to_the_program_is_one_line_too():
    """Started as a program, nothing else reaches stderr (no start-up message, no traceback)."""
    proc = _run("--bogus", timeout=60)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("warpshape-profile: error:")
