"""Evaluation metrics of the paper (pose transfer against a parametric model's ground truth)."""

from __future__ import annotations

import numpy as np
import torch


def pose_transfer_pairs(subjects, num_pairs: int, seed: int = 0) -> np.ndarray:
    """A fixed, seeded set of ``(A, B)`` mesh-index pairs from different subjects.

    Args:
        subjects: ``(N,)`` subject id per mesh (at least two subjects).
        num_pairs: number of pairs ``M``.
        seed: the draw depends on nothing else.

    Returns:
        ``(M, 2)`` int64; ``subjects[A] != subjects[B]`` for every row.
    """
    subjects = np.asarray(subjects)
    if np.unique(subjects).size < 2:
        raise ValueError("pose transfer needs meshes of at least two subjects")
    rng = np.random.default_rng([seed, 7])
    out = np.empty((0, 2), dtype=np.int64)
    while len(out) < num_pairs:
        cand = rng.integers(0, len(subjects), size=(2 * num_pairs, 2))
        cand = cand[subjects[cand[:, 0]] != subjects[cand[:, 1]]]
        out = np.concatenate([out, cand])
    return out[:num_pairs]


def centred(x: torch.Tensor) -> torch.Tensor:
    """``(..., V, 3)`` with each mesh's vertex mean subtracted."""
    return x - x.mean(dim=-2, keepdim=True)


@torch.no_grad()
def pose_transfer_errors(model, dataset, pairs: np.ndarray, batch_size: int = 32, device=None) -> np.ndarray:
    """Per-pair mean per-vertex Euclidean error (millimetres) of ``decode(beta_A, theta_B)``.

    The ground truth is the dataset's generator run with A's shape parameters and B's pose parameters;
    both meshes are centred, with no other alignment (the paper's Table 1 protocol).

    Args:
        model: a :class:`~warpshape.model.ShapePoseAutoencoder`.
        dataset: a parametric :class:`~warpshape.datasets.MeshDataset` (``dataset.parametric``).
        pairs: ``(M, 2)`` mesh indices into ``dataset``.

    Returns:
        ``(M,)`` float64 errors in mm.
    """
    if not dataset.parametric:
        raise ValueError(f"{dataset.name}: pose-transfer error needs a parametric dataset with generate()")
    device = device or next(model.parameters()).device
    out = []
    for s in range(0, len(pairs), batch_size):
        a, b = pairs[s : s + batch_size, 0], pairs[s : s + batch_size, 1]
        xa = torch.as_tensor(dataset.vertices[a], device=device)
        xb = torch.as_tensor(dataset.vertices[b], device=device)
        pred = centred(model.transfer(xa, xb)).double().cpu()
        truth = centred(torch.as_tensor(dataset.generate(dataset.shape_params[a], dataset.pose_params[b])).double())
        out.append((pred - truth).norm(dim=-1).mean(dim=-1).numpy() * 1000.0)
    return np.concatenate(out)


# --------------------------------------------------------------------------------------------------
# codes, reconstruction, PMD
# --------------------------------------------------------------------------------------------------
@torch.no_grad()
def encode_all(model, vertices, batch_size: int = 64, device=None) -> tuple[np.ndarray, np.ndarray]:
    """Codes of ``(N, V, 3)`` meshes: ``beta (N, shape_dim)``, ``theta (N, pose_dim)`` float64."""
    device = device or next(model.parameters()).device
    betas, thetas = [], []
    for s in range(0, len(vertices), batch_size):
        x = torch.as_tensor(np.asarray(vertices[s : s + batch_size]), dtype=torch.float32, device=device)
        b, t = model.encode(x)
        betas.append(b.double().cpu().numpy())
        thetas.append(t.double().cpu().numpy())
    return np.concatenate(betas), np.concatenate(thetas)


@torch.no_grad()
def reconstruction_errors(model, vertices, batch_size: int = 64, device=None) -> np.ndarray:
    """``(N,)`` mean per-vertex Euclidean auto-encoding error (mm) of ``(N, V, 3)`` meshes (metres)."""
    device = device or next(model.parameters()).device
    out = []
    for s in range(0, len(vertices), batch_size):
        x = torch.as_tensor(np.asarray(vertices[s : s + batch_size]), dtype=torch.float32, device=device)
        out.append(((model(x) - x).norm(dim=-1).mean(dim=-1) * 1000.0).double().cpu().numpy())
    return np.concatenate(out)


def pca_reconstruction_errors(train_vertices, test_vertices, components: int) -> np.ndarray:
    """``(M,)`` mean per-vertex error (mm) of a linear model of ``components`` principal components.

    The model is the mean of ``train_vertices`` ``(N, V, 3)`` (metres) plus the span of their first
    ``components`` principal directions; each of ``test_vertices`` ``(M, V, 3)`` is reconstructed as its
    orthogonal projection onto that affine space (the least-squares fit of the model's coefficients),
    and its error is the mean Euclidean distance over vertices. This is the role FLAME plays in the
    paper's Table 3: a linear shape-and-expression model of a given size. The directions are the leading
    right singular vectors of the centred training matrix, found by ARPACK (SciPy ``svds``) without
    forming it centred, so memory stays that of the data.
    """
    from scipy.sparse.linalg import LinearOperator, svds

    X = np.asarray(train_vertices, dtype=np.float64)
    Y = np.asarray(test_vertices, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3 or Y.ndim != 3 or Y.shape[1:] != X.shape[1:]:
        raise ValueError(f"expected train (N, V, 3) and test (M, V, 3) meshes of one topology, got {X.shape} and "
                         f"{Y.shape}")
    n, d = len(X), X.shape[1] * 3
    if not 1 <= components < min(n, d):
        # n meshes span an affine space of n - 1 dimensions: more components would be that model, misnamed
        raise ValueError(f"a PCA of {components} components needs more than {components} training meshes (and "
                         f"vertex coordinates); got {n} meshes of {d // 3} vertices")
    X = X.reshape(n, d)
    mean = X.mean(axis=0)
    if min(n, d) <= 4 * components:  # small: the dense SVD is cheap and exact
        basis = np.linalg.svd(X - mean, full_matrices=False)[2][:components]
    else:
        ones = np.ones(n)
        centred_op = LinearOperator((n, d), dtype=np.float64,
                                    matvec=lambda v: X @ np.ravel(v) - mean @ np.ravel(v),
                                    rmatvec=lambda u: X.T @ np.ravel(u) - mean * (ones @ np.ravel(u)))
        # A fixed start vector: the same data always gives the same basis.
        basis = svds(centred_op, k=components, v0=np.full(n, n ** -0.5), tol=1e-10)[2]  # (k, d) orthonormal rows
    r = Y.reshape(len(Y), d) - mean
    fit = mean + (r @ basis.T) @ basis
    return 1000.0 * np.linalg.norm((fit - Y.reshape(len(Y), d)).reshape(Y.shape), axis=-1).mean(axis=-1)


@torch.no_grad()
def cross_reconstruction_errors(model, vertices, pairs: np.ndarray, batch_size: int = 64, device=None) -> np.ndarray:
    """``(M,)`` error (mm) of ``decode(beta_A, theta_B)`` against ``B`` for pairs of one subject.

    Within a subject the shape is shared, so A's shape in B's pose is B itself: the metric needs no
    generator.
    """
    device = device or next(model.parameters()).device
    out = []
    for s in range(0, len(pairs), batch_size):
        a, b = pairs[s : s + batch_size, 0], pairs[s : s + batch_size, 1]
        xa = torch.as_tensor(np.asarray(vertices[a]), device=device)
        xb = torch.as_tensor(np.asarray(vertices[b]), device=device)
        out.append(((centred(model.transfer(xa, xb)) - centred(xb)).norm(dim=-1).mean(-1) * 1000.0).cpu().numpy())
    return np.concatenate(out).astype(np.float64)


def same_subject_pairs(subjects, num_pairs: int, seed: int = 0) -> np.ndarray:
    """``(M, 2)`` seeded pairs of different meshes of the same subject."""
    subjects = np.asarray(subjects)
    rng = np.random.default_rng([seed, 11])
    order = np.argsort(subjects, kind="stable")
    _, start, count = np.unique(subjects[order], return_index=True, return_counts=True)
    ok = np.flatnonzero(count >= 2)
    if len(ok) == 0:
        raise ValueError("no subject has two meshes")
    g = ok[rng.integers(0, len(ok), num_pairs)]
    i = rng.integers(0, count[g])
    j = (i + 1 + rng.integers(0, count[g] - 1)) % count[g]
    return np.stack([order[start[g] + i], order[start[g] + j]], axis=1)


def pmd(pred, truth) -> np.ndarray:
    """Neural Pose Transfer's Point-wise Mesh Distance per mesh.

    Both meshes are centred on their bounding boxes; the result is the mean over all ``V x 3``
    coordinates of the squared difference, in squared input units (m^2 for metres).

    Args:
        pred, truth: ``(M, V, 3)`` arrays or tensors.

    Returns:
        ``(M,)`` float64.
    """
    p = np.asarray(torch.as_tensor(pred).double().cpu())
    t = np.asarray(torch.as_tensor(truth).double().cpu())
    bbox_centre = lambda x: (x.max(axis=1, keepdims=True) + x.min(axis=1, keepdims=True)) / 2  # noqa: E731
    d = (p - bbox_centre(p)) - (t - bbox_centre(t))
    return (d * d).mean(axis=(1, 2))


@torch.no_grad()
def pose_transfer_predictions(model, dataset, pairs: np.ndarray, batch_size: int = 32, device=None):
    """``(pred, truth)``, each ``(M, V, 3)`` float64 centred, for pairs ``(A, B)``: A's shape in B's pose."""
    device = device or next(model.parameters()).device
    preds, truths = [], []
    for s in range(0, len(pairs), batch_size):
        a, b = pairs[s : s + batch_size, 0], pairs[s : s + batch_size, 1]
        xa = torch.as_tensor(dataset.vertices[a], device=device)
        xb = torch.as_tensor(dataset.vertices[b], device=device)
        preds.append(centred(model.transfer(xa, xb)).double().cpu().numpy())
        truth = dataset.generate(dataset.shape_params[a], dataset.pose_params[b])
        truths.append(centred(torch.as_tensor(truth).double()).numpy())
    return np.concatenate(preds), np.concatenate(truths)


# --------------------------------------------------------------------------------------------------
# retrieval (Table 2)
# --------------------------------------------------------------------------------------------------
def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """``(..., 3)`` axis-angle (radians) -> ``(..., 4)`` unit quaternions ``(w, x, y, z)`` with ``w >= 0``.

    The sign is fixed (``q`` and ``-q`` are one rotation) so that Euclidean distances compare rotations.
    """
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = angle / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(angle > 1e-12, aa / angle, 0.0)
    q = np.concatenate([np.cos(half), axis * np.sin(half)], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def pose_distance_features(pose_params: np.ndarray) -> np.ndarray:
    """``(N, 4J)`` unit quaternions of ``(N, 3J)`` per-joint axis-angle pose parameters (flattened)."""
    p = np.asarray(pose_params, dtype=np.float64)
    if p.shape[1] % 3:
        raise ValueError(f"pose parameters of width {p.shape[1]} are not per-joint axis-angle triples")
    return axis_angle_to_quaternion(p.reshape(len(p), -1, 3)).reshape(len(p), -1)


def pca_project(codes: np.ndarray, dims: int) -> np.ndarray:
    """Project ``(N, D)`` codes on their first ``min(dims, D, N)`` principal components."""
    x = codes - codes.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    k = min(dims, vt.shape[0])
    return x @ vt[:k].T


NEAREST_CHUNK_ELEMENTS = 1 << 22  # float64 differences held at once by nearest_other (32 MiB)


def nearest_other(codes: np.ndarray, exclude: np.ndarray | None = None, groups=None) -> np.ndarray:
    """Index of each row's nearest other row (Euclidean); rows with ``exclude[i, j]`` True, or of the
    same ``groups`` entry, are skipped.

    The squared distances are the plain sums of squared coordinate differences, so ties (equal codes)
    resolve to the lowest index exactly as a dense ``(N, N, D)`` computation would; the rows are done
    in chunks, so memory is ``O(N D)`` per chunk instead of ``O(N^2 D)`` (2.3 GB for the paper's SMAL
    test split of 1600 meshes with 112-dimensional pose codes). ``groups`` bars neighbours chunk by
    chunk too, where an ``exclude`` mask is ``N^2`` booleans (10 GB at AMASS's 10^5 meshes).

    Args:
        codes: ``(N, D)``.
        exclude: optional ``(N, N)`` boolean mask of forbidden neighbours (the diagonal always is).
        groups: optional ``(N,)`` labels (subjects): neighbours of the row's own label are forbidden.

    Returns:
        ``(N,)`` int64 indices (a row with no allowed neighbour gets index 0, as ``argmin`` of all-``inf``
        distances gives).
    """
    codes = np.asarray(codes, dtype=np.float64)
    n, dim = codes.shape
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=bool)
        if exclude.shape != (n, n):
            raise ValueError(f"exclude: expected shape ({n}, {n}), got {exclude.shape}")
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError(f"groups: expected shape ({n},), got {groups.shape}")
    rows = max(1, NEAREST_CHUNK_ELEMENTS // max(1, n * dim))
    out = np.empty(n, dtype=np.int64)
    for s in range(0, n, rows):
        e = min(s + rows, n)
        d = ((codes[s:e, None, :] - codes[None, :, :]) ** 2).sum(-1)  # (e - s, N)
        d[np.arange(e - s), np.arange(s, e)] = np.inf
        if exclude is not None:
            d[exclude[s:e]] = np.inf
        if groups is not None:
            d[groups[s:e, None] == groups[None, :]] = np.inf
        out[s:e] = d.argmin(axis=1)
    return out


def retrieval_errors(beta, theta, shape_params, pose_params, subjects=None, pca=None) -> dict:
    """The paper's Table 2: retrieve by ``beta`` and by ``theta``; report ``E_beta`` and ``E_theta``.

    Args:
        beta: ``(N, S)`` shape codes; theta: ``(N, P)`` pose codes.
        shape_params: ``(N, B)`` ground-truth shape coefficients (a dataset's
            :attr:`~warpshape.datasets.MeshDataset.shape_coefficients`: no model index among them);
            pose_params: ``(N, 3J)`` axis-angle.
        subjects: if given, neighbours are restricted to other subjects.
        pca: ``None``, or ``(shape_dims, pose_dims)`` to retrieve in the codes' PCA spaces (paper: 5, 15).

    Returns:
        ``{"by_beta": {"E_beta", "E_theta"}, "by_theta": {...}}``: mean L2 of the ground-truth
        shape parameters, and of the ground-truth joint rotations as unit quaternions, between each
        query and its retrieved mesh.
    """
    beta, theta = np.asarray(beta, np.float64), np.asarray(theta, np.float64)
    if pca is not None:
        beta, theta = pca_project(beta, pca[0]), pca_project(theta, pca[1])
    shape_gt = np.asarray(shape_params, np.float64)
    pose_gt = pose_distance_features(pose_params)
    groups = None if subjects is None else np.asarray(subjects)
    out = {}
    for name, codes in (("by_beta", beta), ("by_theta", theta)):
        nn_idx = nearest_other(codes, groups=groups)
        out[name] = {
            "E_beta": float(np.linalg.norm(shape_gt - shape_gt[nn_idx], axis=1).mean()),
            "E_theta": float(np.linalg.norm(pose_gt - pose_gt[nn_idx], axis=1).mean()),
        }
    return out


def retrieval_references(shape_params, pose_params, subjects=None) -> dict:
    """What :func:`retrieval_errors` gives on a dataset at the two ends: perfect codes and chance.

    On data with many independent joints (random poses), even perfect pose codes retrieve poses only a
    little closer than chance: the nearest of a few hundred points in a 90-dimensional space is not
    much nearer than any other. These two rows put a model's figures in that scale.

    Args:
        shape_params: ``(N, B)`` ground-truth shape coefficients (as :func:`retrieval_errors`);
            pose_params: ``(N, 3J)`` axis-angle.
        subjects: if given, neighbours are restricted to other subjects (as in :func:`retrieval_errors`).

    Returns:
        ``{"ground_truth": ..., "chance": ...}``, each shaped like :func:`retrieval_errors`' result.
        ``ground_truth`` retrieves with the parameters themselves as codes (the shape parameters, and
        the joint rotations as unit quaternions, which is the metric ``E_theta`` measures). ``chance``
        is the expectation of a uniformly random allowed neighbour: over the queries, the mean of each
        query's mean distance to its allowed neighbours; the same whichever code retrieves.

    Raises:
        ValueError: if some mesh has no allowed neighbour.
    """
    shape_gt = np.asarray(shape_params, np.float64)
    pose_gt = pose_distance_features(pose_params)
    n = len(shape_gt)
    s = None if subjects is None else np.asarray(subjects)

    def allowed(a: int, b: int) -> np.ndarray:  # (b - a, N): the neighbours queries a..b may retrieve
        ok = np.ones((b - a, n), dtype=bool)
        ok[np.arange(b - a), np.arange(a, b)] = False
        if s is not None:
            ok &= s[a:b, None] != s[None, :]
        return ok

    chance = {}
    for key, x in (("E_beta", shape_gt), ("E_theta", pose_gt)):
        total, rows = 0.0, max(1, NEAREST_CHUNK_ELEMENTS // max(1, n * x.shape[1]))
        for a in range(0, n, rows):
            d = np.sqrt(((x[a : a + rows, None, :] - x[None, :, :]) ** 2).sum(-1))
            ok = allowed(a, min(a + rows, n))
            if not ok.any(axis=1).all():
                raise ValueError("retrieval_references: a mesh has no other mesh to retrieve (one subject)")
            total += ((d * ok).sum(axis=1) / ok.sum(axis=1)).sum()  # each query: its mean neighbour
        chance[key] = float(total / n)
    ground_truth = retrieval_errors(shape_gt, pose_gt, shape_gt, pose_params, subjects=subjects)
    return {"ground_truth": ground_truth, "chance": {"by_beta": dict(chance), "by_theta": dict(chance)}}


def summary(values: np.ndarray) -> dict:
    """Mean, median and 90th percentile of a 1-D array (as floats)."""
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90))}


# --------------------------------------------------------------------------------------------------
# the whole report
# --------------------------------------------------------------------------------------------------
PAPER_RETRIEVAL = {"by_beta": {"E_beta": 0.14, "E_theta": 0.94}, "by_theta": {"E_beta": 0.92, "E_theta": 0.76}}


def evaluate(model, dataset, num_pairs: int = 256, seed: int = 0, device=None) -> dict:
    """Every metric of the paper that ``dataset`` allows (see ``docs/method.md``).

    Returns a JSON-able dict with ``reconstruction_mm`` and, for parametric data, ``pose_transfer_mm``
    (mean, median, p90 over ``num_pairs`` pairs of different subjects, both directions), ``pmd`` and
    ``retrieval`` (with and without PCA, and restricted to other subjects); for other data
    ``cross_reconstruction_mm`` within subjects. ``skipped`` says which metrics could not be computed, and why.
    """
    report: dict = {"dataset": dataset.name, "split": dataset.split, "meshes": len(dataset), "skipped": {}}
    report["reconstruction_mm"] = summary(reconstruction_errors(model, dataset.vertices, device=device))
    if dataset.num_subjects >= 2 and dataset.parametric:
        one_way = pose_transfer_pairs(dataset.subjects, max(1, num_pairs // 2), seed)
        pairs = np.concatenate([one_way, one_way[:, ::-1]])
        pred, truth = pose_transfer_predictions(model, dataset, pairs, device=device)
        report["pose_transfer_mm"] = summary(np.linalg.norm(pred - truth, axis=-1).mean(-1) * 1000.0)
        report["pose_transfer_mm"]["pairs"] = int(len(pairs))
        report["pmd"] = summary(pmd(pred, truth))
    else:
        why = "needs a parametric dataset (generate())" if not dataset.parametric else "needs two subjects"
        report["skipped"]["pose_transfer_mm"] = why
        report["skipped"]["pmd"] = why
    try:
        pairs = same_subject_pairs(dataset.subjects, num_pairs, seed)
        report["cross_reconstruction_mm"] = summary(cross_reconstruction_errors(model, dataset.vertices, pairs, device=device))
    except ValueError as exc:
        report["skipped"]["cross_reconstruction_mm"] = str(exc)
    pose_ok = dataset.pose_params is not None and dataset.pose_params.shape[1] % 3 == 0
    if dataset.shape_params is not None and pose_ok and len(dataset) >= 3:
        beta, theta = encode_all(model, dataset.vertices, device=device)
        dims = (min(5, beta.shape[1]), min(15, theta.shape[1]))
        shape_gt = dataset.shape_coefficients  # without a model index (gender, hand side): no shape coefficient
        report["retrieval"] = {
            "raw": retrieval_errors(beta, theta, shape_gt, dataset.pose_params),
            "pca": retrieval_errors(beta, theta, shape_gt, dataset.pose_params, pca=dims),
            "pca_dims": list(dims),
        }
        if dataset.num_subjects >= 2:
            report["retrieval"]["raw_other_subjects"] = retrieval_errors(
                beta, theta, shape_gt, dataset.pose_params, subjects=dataset.subjects)
            report["retrieval"]["pca_other_subjects"] = retrieval_errors(
                beta, theta, shape_gt, dataset.pose_params, subjects=dataset.subjects, pca=dims)
    else:
        report["skipped"]["retrieval"] = "needs ground-truth shape parameters and per-joint axis-angle poses"
    return report


def format_report(report: dict) -> str:
    """A readable table of :func:`evaluate`'s report."""
    lines = [f"dataset {report['dataset']} ({report['split']}, {report['meshes']} meshes)", ""]
    lines.append(f"{'metric':34s} {'mean':>10s} {'median':>10s} {'p90':>10s}")
    for key, label in (("pose_transfer_mm", "pose transfer (mm)"), ("pmd", "PMD (m^2)"),
                       ("reconstruction_mm", "reconstruction (mm)"),
                       ("cross_reconstruction_mm", "cross-reconstruction (mm)")):
        if key in report:
            r = report[key]
            fmt = "{:10.3e}" if key == "pmd" else "{:10.2f}"
            lines.append(f"{label:34s} " + " ".join(fmt.format(r[k]) for k in ("mean", "median", "p90")))
    if "retrieval" in report:
        lines += ["", f"{'retrieval':34s} {'E_beta':>10s} {'E_theta':>10s}   paper (E_beta / E_theta)"]
        for space in ("raw", "pca", "raw_other_subjects", "pca_other_subjects"):
            if space not in report["retrieval"]:
                continue
            for by in ("by_beta", "by_theta"):
                r = report["retrieval"][space][by]
                paper = PAPER_RETRIEVAL[by] if space == "raw" else None
                ref = f"   {paper['E_beta']:.2f} / {paper['E_theta']:.2f}" if paper else ""
                lines.append(f"{space + ' ' + by.replace('_', ' '):34s} {r['E_beta']:10.3f} {r['E_theta']:10.3f}{ref}")
    for key, why in report.get("skipped", {}).items():
        lines.append(f"not computed: {key}: {why}")
    return "\n".join(lines)
