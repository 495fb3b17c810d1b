"""What a training run is set by: :class:`TrainConfig`, the named presets, and :func:`config_from_preset`,
the one place where a preset, a dataset and a command's options become a run's two configurations
(``warpshape-train`` and ``warpshape-experiment`` both call it).
"""

from __future__ import annotations

from dataclasses import dataclass

from warpshape.model import ModelConfig, default_code_sizes

from .losses import NOISE_AMPLITUDE

VARIANTS = ("full", "no-arap", "no-self-consistency", "supervised")
SCALE_AUGMENTATIONS = ("batch", "size")
ARAP_BACKENDS = ("warp", "torch", "numpy")

# Schedules. "paper": the release (200 epochs, batch 64, AdamW 1e-3, cosine warm restarts every 50
# epochs down to 1e-5, stepped every iteration). "quick": one cosine cycle sized so that the default
# dataset (3,456 training meshes, 432 steps an epoch) trains on a 2-core CPU within a quarter of an
# hour, with room for a slower machine, at batch 8 (batch 16 learned less per mesh seen in the same
# time; other learning rates than 1e-3 did worse); 19 epochs, two more than the fewest that bring the
# held-out reconstruction under 20 mm. "long": the quick preset's model and recipe over 48 epochs,
# within an hour. docs/training.md has what each takes and reaches, docs/learning_curves.md the
# measurements behind every quick-preset choice.
# Both CPU presets give T's scale per mesh, to the size of a random training mesh ("size"): the
# quadrupeds span 10x in size and the release's +-30 % per batch let the pose code carry it; hiding it
# lowered the pose-transfer error at equal steps, for a little reconstruction.
PRESETS = {
    "quick": dict(epochs=19, batch_size=8, lr=1e-3, eta_min=1e-5, restart_epochs=None, scale_augmentation="size"),
    "long": dict(epochs=48, batch_size=8, lr=1e-3, eta_min=1e-5, restart_epochs=None, scale_augmentation="size"),
    "paper": dict(epochs=200, batch_size=64, lr=1e-3, eta_min=1e-5, restart_epochs=50),
}
# ModelConfig fields a preset sets. "quick" and "long", chosen on the default 2,500-vertex quadruped
# (docs/learning_curves.md):
# - levels are dropped while the coarsest would have fewer than 100 vertices, but not below two: there
#   two levels (2500 -> 625 -> 157) instead of the release's four (-> 10), which learned faster and cost
#   less per step; one level did not disentangle (so anny's 1,229-vertex bodies keep two, 77 coarsest);
# - one-ring spirals on every level (the release: two rings on the two finest): on 2,500 vertices a
#   one-ring covers about the share of the surface that a two-ring covers on SMPL's 6,890; the same
#   error per step at less cost;
# - twice the release's widths: less pose-transfer error at the same steps, for a little more per step.
# "paper" is the release's architecture as it is.
CPU_MODEL = dict(min_coarse_vertices=100, min_levels=2, hops=(1, 1, 1, 1), shape_channels=(8, 16, 32, 64),
                 pose_channels=(24, 48, 96, 192), decoder_channels=(256, 128, 64, 32))
PRESET_MODELS = {"quick": CPU_MODEL, "long": CPU_MODEL, "paper": {}}

# Faces move by millimetres from one expression to the next, and the release's centimetre of noise
# buries that in what the pose encoder sees; a tenth of it extrapolated to a held-out expression far
# better (docs/learning_curves.md has the measurement).
EXPRESSION_NOISE = 0.001


@dataclass
class TrainConfig:
    """Settings of a training run.

    Attributes:
        epochs, batch_size, lr, eta_min: schedule (``batch_size`` is the global batch over all ranks).
        restart_epochs: cosine warm-restart period in epochs (``None``: one cycle over the run).
        variant: ``"full"``, ``"no-arap"``, ``"no-self-consistency"`` or ``"supervised"`` (Table 1).
        arap_backend: ``"warp"``, ``"torch"`` (the same CG in plain torch ops: with ``kernels="torch"``,
            a step with no Warp kernel) or ``"numpy"`` (the reference).
        anchor_fraction: range of the share of ARAP anchors, drawn per batch (release: 1-10 %).
        seed: seeds triplets, augmentation, anchors and the initial weights.
        val_pairs: held-out pose-transfer pairs evaluated per epoch (parametric data only).
        augment_proxy: apply the augmentation ``T`` to the ARAP-refined proxy before the pose encoder
            (the paper's Fig. 2); the authors' release feeds it without ``T`` (``docs/method.md``).
        scale_augmentation: the scale of ``T``: ``"batch"`` (the release: one factor in [0.7, 1.3] per
            batch) or ``"size"`` (every mesh given the size of a random training mesh, +-30 %, so the
            pose code cannot carry the subject's size; ``docs/learning_curves.md``).
        noise: amplitude of ``T``'s uniform noise per coordinate, metres (the release's 0.01;
            :func:`default_noise` gives data with expression classes 0.001).
        preset: the name of the :data:`PRESETS` entry the schedule came from (``None``: set by hand).
            Recorded so that a run is not resumed under another preset: ``long`` and ``quick`` share
            a model, and a quick run continued with ``long``'s epochs would keep quick's cosine period.
    """

    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-3
    eta_min: float = 1e-5
    restart_epochs: int | None = None
    variant: str = "full"
    arap_backend: str = "warp"
    anchor_fraction: tuple[float, float] = (0.01, 0.10)
    seed: int = 0
    val_pairs: int = 64
    augment_proxy: bool = True
    scale_augmentation: str = "batch"
    noise: float = NOISE_AMPLITUDE
    preset: str | None = None

    def __post_init__(self):
        if self.preset is not None and self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {', '.join(VARIANTS)}")
        if self.scale_augmentation not in SCALE_AUGMENTATIONS:
            raise ValueError(f"unknown scale augmentation {self.scale_augmentation!r}; expected "
                             f"{' or '.join(SCALE_AUGMENTATIONS)}")
        if self.arap_backend not in ARAP_BACKENDS:
            raise ValueError(f"unknown ARAP backend {self.arap_backend!r}; expected warp, torch or numpy")
        if self.epochs < 1 or self.batch_size < 1 or not 0 < self.lr < float("inf"):
            raise ValueError("epochs and batch size must be >= 1 and the learning rate a finite number > 0")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not 0 <= self.noise < float("inf"):
            raise ValueError(f"noise must be a finite number >= 0 (metres), got {self.noise}")
        self.anchor_fraction = tuple(float(x) for x in self.anchor_fraction)
        lo, hi = self.anchor_fraction
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"anchor_fraction must satisfy 0 < lo <= hi <= 1, got {self.anchor_fraction}")


def default_noise(dataset) -> float:
    """``TrainConfig.noise`` for ``dataset``, the one rule every tool follows: data with expression
    classes (faces, COMA-layout folders) get :data:`EXPRESSION_NOISE`, the rest the release's 0.01 m."""
    return EXPRESSION_NOISE if getattr(dataset, "expressions", None) is not None else NOISE_AMPLITUDE


def preset_data_options(preset: str, dataset: str, options: dict) -> dict:
    """``options`` (a dataset's keyword options, changed in place and returned) with what ``preset``
    implies for the data: the paper schedule trains on the paper's 100 x 160 animals (``smal``'s data
    preset ``paper``) unless the options name a data preset themselves."""
    if preset == "paper" and str(dataset) == "smal":
        options.setdefault("preset", "paper")
    return options


def config_from_preset(preset: str, dataset, *, epochs: int | None = None, batch_size: int | None = None,
                       lr: float | None = None, noise: float | None = None, shape_dim: int | None = None,
                       pose_dim: int | None = None, kernels: str = "warp", **settings):
    """The run a preset trains on ``dataset``: ``(TrainConfig, ModelConfig)``.

    Args:
        preset: a :data:`PRESETS` name (recorded in the ``TrainConfig``).
        dataset: the :class:`~warpshape.datasets.MeshDataset` the run trains on (its expression classes,
            if any, pick the default noise and code sizes).
        epochs, batch_size, lr: the schedule's values in place of the preset's (``None``: the preset's).
        noise: the augmentation's noise amplitude in metres (``None``: :func:`default_noise`).
        shape_dim, pose_dim: code sizes (``None``: :func:`~warpshape.model.default_code_sizes`).
        kernels: the model's spiral/pooling ops, ``"warp"`` or ``"torch"``.
        settings: the other :class:`TrainConfig` fields (``variant``, ``arap_backend``, ``seed``,
            ``val_pairs``, ...).

    Raises:
        ValueError: an unknown preset or a setting :class:`TrainConfig` or
            :class:`~warpshape.model.ModelConfig` refuses.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    schedule = dict(PRESETS[preset])
    for key, value in (("epochs", epochs), ("batch_size", batch_size), ("lr", lr)):
        if value is not None:
            schedule[key] = value
    schedule["noise"] = noise if noise is not None else default_noise(dataset)
    config = TrainConfig(**schedule, **settings, preset=preset)
    default_shape, default_pose = default_code_sizes(dataset)
    model_config = ModelConfig(**PRESET_MODELS[preset], shape_dim=shape_dim or default_shape,
                               pose_dim=pose_dim or default_pose, kernels=kernels)
    return config, model_config


def preset_schedule(config: TrainConfig) -> dict:
    """The settings of ``config`` that its preset sets, and the noise: the schedule the experiments'
    tables record (``config.preset`` must be set)."""
    return {**{key: getattr(config, key) for key in PRESETS[config.preset]}, "noise": config.noise}


__all__ = ["ARAP_BACKENDS", "CPU_MODEL", "EXPRESSION_NOISE", "PRESETS", "PRESET_MODELS", "SCALE_AUGMENTATIONS",
           "VARIANTS", "TrainConfig", "config_from_preset", "default_noise", "preset_data_options",
           "preset_schedule"]
