"""Trained models shipped with warpshape, loaded by name wherever a checkpoint is taken.

Each shipped model is one file of this package, ``<name>.pt``, written by :func:`pack` from a
``warpshape-train`` checkpoint: the model's weights in float16 (restored to float32 when read), its
template, hierarchy and config, the dataset recipe it was trained on, its card (:func:`card`: data,
preset, commit, training time and load, held-out figures, licence, the command that retrains it), and
a few held-out meshes of its test split with the generator's truth for pose transfers between them
(:func:`samples`), so that it can be tried and checked without making its dataset. No optimiser
state: a shipped model is for use, not for ``--resume``.

``--checkpoint smal`` (any command) and ``warpshape.load_model("smal")`` take a shipped model by name;
a path that exists wins over a name (:func:`resolve`). ``warpshape-models`` lists them with their cards.
The files hold tensors and plain values only and are read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..checkpoint import MODEL_FORMAT, read_checkpoint, resolve  # noqa: F401  (warpshape.models' names too)
from ..checkpoint import shipped_names as names
from ..checkpoint import shipped_path as path_of

__all__ = ["MODEL_FORMAT", "card", "card_markdown", "names", "pack", "path_of", "resolve", "samples", "samples_of"]


def _read(name: str) -> dict:
    return read_checkpoint(path_of(name))


def card(name: str) -> dict:
    """The card of the shipped model ``name``: a JSON-able dict (see :func:`pack`)."""
    return dict(_read(name)["card"])


def samples(name: str) -> dict:
    """Held-out meshes of the shipped model ``name``'s test split.

    Returns:
        ``{"vertices": (K, V, 3) float32 metres, centred, "subjects": (K,) int64, "indices": (K,) int64
        (their rows in the test split), "pairs": (P, 2) int64 (rows of ``vertices``: shape, pose),
        "truth": (P, V, 3) float32 or None (the generator's mesh of the first's shape in the second's
        pose, centred)}``, NumPy arrays.
    """
    return samples_of(_read(name))


def samples_of(model_file: dict) -> dict:
    """:func:`samples` of a shipped model file already read (:func:`~warpshape.checkpoint.read_checkpoint`)."""
    return {k: (None if v is None else v.numpy()) for k, v in model_file["samples"].items()}


def pack(checkpoint, out, card: dict, num_samples: int = 8, seed: int = 0) -> Path:
    """Write a shipped model file from a ``warpshape-train`` checkpoint.

    Args:
        checkpoint: the run's ``checkpoint.pt`` (or its folder).
        out: the file to write (``warpshape/models/<name>.pt``), atomically.
        card: the card's figures and facts (:func:`card_markdown` shows what it holds); the held-out
            figures of the shipped weights on the samples are added here (``samples_mm``).
        num_samples: held-out meshes kept, from as many subjects as the test split has (up to this).
        seed: which meshes of those subjects.

    Returns:
        ``out``.
    """
    import numpy as np
    import torch

    from ..checkpoint import load_data
    from ..export import pick_meshes
    from ..files import atomic_write
    from ..model import ShapePoseAutoencoder

    ckpt = read_checkpoint(checkpoint)
    if ckpt.get("format") == MODEL_FORMAT:
        raise ValueError(f"{checkpoint}: already a shipped model")
    model = ShapePoseAutoencoder.from_export(ckpt["model_export"])
    # The learnt weights in float16; the buffers (normalisation, the operators built from the hierarchy,
    # which the reader checks against it) as they are.
    learnt = {name for name, _ in model.named_parameters()}
    weights = {k: (v.half() if k in learnt and v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    model.load_state_dict({k: v.float() if v.dtype == torch.float16 else v for k, v in weights.items()})
    model.eval()
    test = load_data(ckpt["dataset"], "test", checkpoint, quiet=True)
    rows = pick_meshes(test.subjects, num_samples, seed)
    rng = np.random.default_rng(seed)
    vertices = np.asarray(test.vertices[rows], dtype=np.float32)
    pairs = np.array([(i, j) for i in range(len(rows)) for j in range(len(rows))
                      if test.subjects[rows[i]] != test.subjects[rows[j]]], dtype=np.int64).reshape(-1, 2)
    pairs = pairs[rng.permutation(len(pairs))[: 2 * len(rows)]]
    truth = None
    if test.parametric and len(pairs):
        gen = test.generate(test.shape_params[rows[pairs[:, 0]]], test.pose_params[rows[pairs[:, 1]]])
        truth = np.asarray(gen, dtype=np.float32)
        truth -= truth.mean(axis=1, keepdims=True)
    figures = sample_errors(model, vertices, pairs, truth)
    shipped = {
        "format": MODEL_FORMAT,
        "model": weights,
        "model_export": ckpt["model_export"],
        "dataset": ckpt["dataset"],
        "train_config": ckpt["train_config"],
        "epoch": ckpt["epoch"],
        "card": {**card, "samples_mm": figures},
        "samples": {"vertices": torch.from_numpy(vertices), "subjects": torch.from_numpy(test.subjects[rows]),
                    "indices": torch.from_numpy(rows), "pairs": torch.from_numpy(pairs),
                    "truth": None if truth is None else torch.from_numpy(truth)},
    }
    out = Path(out)
    with atomic_write(out) as fh:
        torch.save(shipped, fh)
    return out


def sample_errors(model, vertices, pairs, truth) -> dict:
    """The model's errors on held-out meshes, in millimetres: ``{"reconstruction": mean, "pose_transfer":
    mean or None}`` (reconstruction: mean per-vertex distance of each mesh's auto-encoding; pose transfer:
    of ``decode(beta_A, theta_B)`` from the generator's ``truth`` of each pair ``(A, B)``, both centred).

    Args:
        vertices: ``(K, V, 3)`` float32 metres; pairs: ``(P, 2)`` int64 rows; truth: ``(P, V, 3)`` or None.
    """
    import numpy as np

    from ..evaluation import reconstruction_errors

    out = {"reconstruction": float(np.mean(reconstruction_errors(model, vertices))), "pose_transfer": None}
    if truth is not None and len(pairs):
        import torch

        with torch.no_grad():
            x = torch.as_tensor(vertices)
            y = model.transfer(x[pairs[:, 0]], x[pairs[:, 1]]).numpy()
        y = y - y.mean(axis=1, keepdims=True)
        out["pose_transfer"] = float(np.linalg.norm(y - truth, axis=-1).mean() * 1000.0)
    return out


def card_markdown(name: str) -> str:
    """The card of shipped model ``name`` as a Markdown section (what ``docs/models.md`` holds)."""
    c = card(name)
    ev = c.get("eval", {})

    def fig(d, key):
        s = d.get(key) or {}
        return " / ".join(f"{s[k]:.2f}" for k in ("mean", "median", "p90") if k in s) or "n/a"

    lines = [f"## {name}", "", c.get("summary", ""), "",
             "| | |", "| --- | --- |",
             f"| data | {c['data']} |",
             f"| preset | {c['preset']} ({c['epochs']} epochs), seed {c['seed']} |",
             f"| trained | {c['trained']}, commit {c['commit']}, {c['training_minutes']:.0f} min of epochs "
             f"({c['machine']}) |",
             f"| size | {c['parameters']:,} weights, {c['file_kib']:,} KiB shipped (float16) |"]
    if "pose_transfer_mm" in ev:
        lines.append(f"| pose transfer, mm (mean / median / p90) | {fig(ev, 'pose_transfer_mm')} on "
                     f"{ev['pose_transfer_mm'].get('pairs', '?')} held-out pairs |")
    lines.append(f"| reconstruction, mm (mean / median / p90) | {fig(ev, 'reconstruction_mm')} on "
                 f"{ev.get('meshes', '?')} held-out meshes |")
    r = (ev.get("retrieval") or {}).get("raw")
    if r:
        lines.append(f"| retrieval by shape code: E_beta / E_theta | {r['by_beta']['E_beta']:.3f} / "
                     f"{r['by_beta']['E_theta']:.3f} |")
        lines.append(f"| retrieval by pose code: E_beta / E_theta | {r['by_theta']['E_beta']:.3f} / "
                     f"{r['by_theta']['E_theta']:.3f} |")
    s = c.get("samples_mm", {})
    samples_text = f"reconstruction {s.get('reconstruction', float('nan')):.2f}"
    if s.get("pose_transfer") is not None:
        samples_text += f", pose transfer {s['pose_transfer']:.2f}"
    lines += [f"| on its shipped samples, mm | {samples_text} |",
              f"| licence | {c['licence']} |",
              f"| retrain | `{c['command']}` |", ""]
    return "\n".join(lines)


def _json(obj) -> str:
    return json.dumps(obj, indent=2, default=str)
