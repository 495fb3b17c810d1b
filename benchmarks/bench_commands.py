"""How long a user waits for one command, against the floor of starting Python with torch and Warp (run by hand).

    python benchmarks/bench_commands.py [--model smal] [--rounds 5]

Every measurement is a fresh process, as a user starts it, timed from start to exit:

* ``floor``: ``python -c "import torch, warp"``, what any command that uses a model pays first;
* ``--help``: ``warpshape-transfer --help`` (the commands import torch only once they run);
* ``transfer``: ``warpshape-transfer --checkpoint MODEL --shape A.obj --pose B.obj -o out.obj`` on two of
  the shipped model's held-out meshes (``warpshape-export``), the template's own topology, on the CPU;
* ``transfer, 7 poses``: the same with a folder of seven pose meshes (the model's other samples).

The configurations run ``--rounds`` times in turn, so the load of other jobs falls on all of them alike;
each figure is the median wall time of its rounds, and ``x floor`` divides it by the floor's. In one
in-process transfer the checkpoint is opened through a counting wrapper of ``torch.load``, and the
count is printed: a command reads its checkpoint once. Prints the 1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _load() -> str:
    return open("/proc/loadavg").read().split()[0] if os.path.exists("/proc/loadavg") else "n/a"


def _wall(cmd: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def _checkpoint_reads(model: str, shape: Path, pose: Path, out: Path) -> int:
    """``torch.load`` calls of one in-process ``warpshape-transfer`` with seven poses."""
    import torch

    from warpshape.cli import transfer as transfer_cli

    calls = []
    original = torch.load

    def counting(*args, **kwargs):
        calls.append(args[0] if args else kwargs.get("f"))
        return original(*args, **kwargs)

    torch.load = counting
    try:
        with contextlib.redirect_stdout(io.StringIO()):
                transfer_cli.main(["--checkpoint", model, "--shape", str(shape), "--pose", str(pose), "-o", str(out)])
    finally:
        torch.load = original
    return len(calls)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="smal", help="a shipped model's name or a checkpoint")
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)
    bin_dir = Path(sys.executable).parent
    export, transfer = (shutil.which(name) or str(bin_dir / name) for name in ("warpshape-export", "warpshape-transfer"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([export, "--checkpoint", args.model, "--count", "8", "--out", str(tmp / "m")], check=True,
                       stdout=subprocess.DEVNULL)
        meshes = sorted((tmp / "m").glob("*.obj"))
        (tmp / "poses").mkdir()
        for m in meshes[1:]:
            shutil.copy(m, tmp / "poses" / m.name)
        rows = {
            "floor": [sys.executable, "-c", "import torch, warp"],
            "--help": [transfer, "--help"],
            "transfer": [transfer, "--checkpoint", args.model, "--shape", str(meshes[0]), "--pose", str(meshes[1]),
                         "-o", str(tmp / "out.obj")],
            "transfer, 7 poses": [transfer, "--checkpoint", args.model, "--shape", str(meshes[0]), "--pose",
                                  str(tmp / "poses"), "-o", str(tmp / "seq" / "out.obj")],
        }
        print(f"load before {_load()}")
        times = {name: [] for name in rows}
        for _ in range(args.rounds):
            for name, cmd in rows.items():
                times[name].append(_wall(cmd))
        floor = statistics.median(times["floor"])
        print(f"{'command':20s} {'median s':>9s} {'x floor':>8s}")
        for name, ts in times.items():
            med = statistics.median(ts)
            print(f"{name:20s} {med:9.2f} {med / floor:8.2f}")
        reads = _checkpoint_reads(args.model, meshes[0], tmp / "poses", tmp / "seq2" / "out.obj")
        print(f"checkpoint reads in one transfer with 7 poses: {reads}")
        print(f"load after {_load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
