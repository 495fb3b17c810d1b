"""Make a shipped model from a finished warpshape-train run: pack it, evaluate the shipped (float16)
weights on the held-out subjects as warpshape-eval does, write the card into the model file, and
rewrite docs/models.md from every card.

    python docs/models/make.py NAME RUN_DIR --command "..." --machine "..." [--commit SHA]

NAME is the shipped name (smal, humans, hands, faces); RUN_DIR the run's folder; --command the exact
command line that trained it (the card's retrain line); --machine the machine and its load while it
trained. The evaluation is written beside this script as NAME-eval.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LICENCES = {
    "smal": "MIT (the weights, and warpshape's own quadruped they were trained on)",
    "humans": "MIT (the weights); trained on meshes of anny (Apache-2.0 code, CC0 MakeHuman assets)",
    "hands": "MIT (the weights); trained on meshes of anny (Apache-2.0 code, CC0 MakeHuman assets)",
    "faces": "MIT (the weights); trained on meshes of anny (Apache-2.0 code, CC0 MakeHuman assets)",
}
SUMMARIES = {
    "smal": "Quadrupeds (cats, dogs, horses, cows, hippos) of warpshape's SMAL-like model: the default data of "
            "`warpshape-train`.",
    "humans": "Whole human bodies of anny (the paper's AMASS experiment, on a parametric human that ships with "
              "its package).",
    "hands": "Right hands of anny (the paper's MANO experiment).",
    "faces": "Faces of anny with twelve expression classes (the paper's COMA experiment, all classes trained "
             "on; 4 + 4 dimensional codes).",
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("name", choices=sorted(LICENCES))
    p.add_argument("run")
    p.add_argument("--command", required=True)
    p.add_argument("--machine", required=True)
    p.add_argument("--commit", default=None, help="the commit the run trained at (default: HEAD)")
    args = p.parse_args()

    import torch

    from warpshape import models
    from warpshape.checkpoint import load_data, read_checkpoint
    from warpshape.evaluation import evaluate
    from warpshape.checkpoint import load_model

    run = Path(args.run)
    ckpt = read_checkpoint(run)
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train = load_data(ckpt["dataset"], "train", run, quiet=True)
    test = load_data(ckpt["dataset"], "test", run, quiet=True)
    commit = args.commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                           text=True).stdout.strip()
    cfg = ckpt["train_config"]
    card = dict(
        summary=SUMMARIES[args.name], dataset=ckpt["dataset"]["name"],
        data=(f"{train.description}; dataset options {json.dumps(ckpt['dataset'].get('resolved', {}))}; "
              f"{train.num_subjects} training subjects ({len(train)} meshes), {test.num_subjects} held out "
              f"({len(test)} meshes), split by subject"),
        preset=cfg.get("preset"), epochs=int(ckpt["epoch"]), seed=int(cfg.get("seed", 0)),
        trained=date.fromtimestamp((run / "checkpoint.pt").stat().st_mtime).isoformat(), commit=commit,
        training_minutes=sum(m["seconds"] for m in metrics) / 60.0, machine=args.machine,
        parameters=sum(v.numel() for k, v in ckpt["model"].items() if "weight" in k or "bias" in k),
        licence=LICENCES[args.name], command=args.command, eval={},
    )
    out = ROOT / "warpshape" / "models" / f"{args.name}.pt"
    models.pack(run, out, card)
    model = load_model(out)  # the shipped float16 weights
    report = evaluate(model, test, num_pairs=256, seed=0)
    report["checkpoint"] = args.name
    (Path(__file__).parent / f"{args.name}-eval.json").write_text(json.dumps(report, indent=2) + "\n")
    card.update(eval=report, parameters=sum(p.numel() for p in model.parameters()))
    for _ in range(2):  # the card's own size is in the file: the second pass writes the file's size
        card["file_kib"] = out.stat().st_size // 1024
        models.pack(run, out, card)
    torch.set_num_threads(1)
    from warpshape.cli.models import page

    (ROOT / "docs" / "models.md").write_text(page(models.names()) + "\n")
    print(models.card_markdown(args.name))
    return 0


if __name__ == "__main__":
    sys.exit(main())
