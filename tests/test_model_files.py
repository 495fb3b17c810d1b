"""No model file runs code: hostile pickles through the reader and through every entry point that
reads a body-model file (train, eval, retrieve and experiment's --body-model, --mano-model,
--mano-left-model, --smal-model, the SMAL data file beside it, WARPSHAPE_SMAL_MODEL, and a checkpoint
whose data recipe names such a file). Each case asserts the one-line refusal naming the global and
that the payload's marker file never appeared."""

from __future__ import annotations

import os
import pickle
import sys

import numpy as np
import pytest
import torch

from warpshape.cli import experiment as experiment_cli
from warpshape.cli import eval as eval_cli, retrieve as retrieve_cli
from warpshape.datasets import load
from warpshape.datasets.body_model import read_model_file
from warpshape.synthetic import body_model_arrays, write_amass_sequence, write_body_model
from warpshape.cli import train as train_cli

from test_robustness import refused, train_args, write_npz

RUNSTRING = "numpy.testing._private.utils.runstring"


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _string(text: str) -> bytes:
    data = text.encode()
    return b"X" + len(data).to_bytes(4, "little") + data


def _call(callee: bytes, *args: bytes, proto: int = 2) -> bytes:
    """A pickle whose load calls ``callee`` (opcodes pushing a callable) on ``args`` (opcodes pushing one
    argument each)."""
    return bytes([0x80, proto]) + callee + b"(" + b"".join(args) + b"tR."


def _body(pickled: bytes) -> bytes:
    """``pickled`` without its protocol header and STOP, to nest it inside another pickle."""
    return pickled[2:-1]


RUNS = lambda code: _call(_global("numpy.testing._private.utils", "runstring"), _string(code), b"}")  # noqa: E731


class _Shell:
    """Unpickling this object runs ``touch marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def payloads(tmp_path, marker) -> dict:
    """Hostile model pickles, each of which would create ``marker`` under a prefix rule for NumPy."""
    touch = f"open({str(marker)!r}, 'w').close()"
    inner = tmp_path / "inner.npy"
    inner.write_bytes(pickle.dumps(_Shell(marker), protocol=2))
    # a model dict whose one value is a call, so the payload hides among real-looking keys
    return {
        "runstring": RUNS(touch),
        "numpy.load with allow_pickle": _call(_global("numpy", "load"), _string(str(inner)), b"N", b"\x88"),
        # STACK_GLOBAL: the standard find_class walks a dotted name attribute by attribute
        "a protocol-4 dotted walk": _call(_string("numpy") + _string("testing._private.utils.runstring") + b"\x93",
                                          _string(touch), b"}", proto=4),
        "builtins.exec": _call(_global("builtins", "exec"), _string(touch)),
        "os.system": _call(_global("os", "system"), _string(f"touch {marker}")),
        "hidden in a model dict": b"\x80\x02}(" + _string("v_template") + _body(RUNS(touch)) + b"u.",
        "numpy.f2py": _call(_global("numpy.f2py", "run_main"), b"]"),
        "_codecs.encode with another codec": _call(_global("_codecs", "encode"), _string(touch), _string("rot13")),
        # the steps of a memory-corruption chain through allowed globals alone: setting attributes of an
        # allowed function (BUILD), an array over a buffer, object arrays, writing into an array (SETITEM)
        "BUILD on an allowed function": b"\x80\x02" + _global("copyreg", "_reconstructor") + b"N}"
                                        + _string("__array_interface__") + b"K\x01s\x86b.",
        "numpy.ndarray over a buffer": _call(_global("numpy", "ndarray"), b"K\x01\x85", _string("O"),
                                             b"C\x08" + bytes(8)),
        "an object dtype": _call(_global("numpy", "dtype"), _string("O"), b"\x89", b"\x88"),
        "SETITEM into an array": b"\x80\x02" + _body(_call(_global("numpy.core.multiarray", "_reconstruct"),
                                                               _global("numpy", "ndarray"), b"K\x00\x85",
                                                               b"C\x01b"))
                                 + b"K\x00K\x01s.",
    }


@pytest.fixture()
def marker(tmp_path):
    m = tmp_path / "payload-ran"
    yield m
    assert not m.exists(), "a payload ran"


def test_the_payloads_would_run_under_a_numpy_prefix_rule(tmp_path, marker):
    """The payloads are real: the standard unpickler runs the first one."""
    pickle.loads(payloads(tmp_path, marker)["runstring"])
    assert marker.exists()
    marker.unlink()


@pytest.mark.parametrize("name", ["runstring", "numpy.load with allow_pickle", "a protocol-4 dotted walk",
                                  "builtins.exec", "os.system", "hidden in a model dict", "numpy.f2py",
                                  "_codecs.encode with another codec", "BUILD on an allowed function",
                                  "numpy.ndarray over a buffer", "an object dtype", "SETITEM into an array"])
def test_every_payload_is_refused_by_the_reader(tmp_path, marker, name):
    path = tmp_path / "SMPLH_MALE.pkl"
    path.write_bytes(payloads(tmp_path, marker)[name])
    with pytest.raises(ValueError, match=r"SMPLH_MALE\.pkl: refusing") as e:
        read_model_file(path)
    assert "\n" not in str(e.value)


def test_released_structures_still_read(tmp_path, monkeypatch):
    """What the released pickles hold reads under the allow-list: chumpy objects, scipy.sparse matrices
    (csc, csr, coo), NumPy arrays and scalars, bytes and strings, in protocols 2, 4 and 5."""
    import scipy.sparse as sp

    arrays = body_model_arrays("smplh", num_vertices=60, seed=3)
    for proto in (2, 4, 5):
        data = dict(arrays, J_regressor=sp.csc_matrix(arrays["J_regressor"]), csr=sp.csr_matrix(np.eye(3)),
                    coo=sp.coo_matrix(np.eye(2)), scalar=np.float64(2.5), raw=b"\x00\xff", text="lbs",
                    ints=np.arange(4, dtype=np.uint32))
        path = tmp_path / f"model{proto}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=proto))
        d = read_model_file(path)
        np.testing.assert_array_equal(d["J_regressor"], arrays["J_regressor"])
        np.testing.assert_array_equal(d["csr"], np.eye(3))
        np.testing.assert_array_equal(d["coo"], np.eye(2))
        assert d["scalar"] == 2.5 and d["raw"] == b"\x00\xff" and d["text"] == "lbs"
        np.testing.assert_array_equal(d["v_template"], arrays["v_template"])


def _hostile(tmp_path, name="SMPLH_MALE.pkl"):
    path = tmp_path / "models" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    touch = f"open({str(tmp_path / 'payload-ran')!r}, 'w').close()"
    path.write_bytes(RUNS(touch))
    return path


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    out = d / "run"
    assert train_cli.main(train_args(write_npz(d / "tiny.npz"), out)) == 0
    return out


@pytest.fixture()
def amass_root(tmp_path):
    root = tmp_path / "amass"
    write_amass_sequence(root / "CMU" / "01" / "01_poses.npz", 60, "male")
    write_amass_sequence(root / "Transitions_mocap" / "02" / "01_poses.npz", 60, "male", seed=1)
    return root


def test_body_model_options_of_every_command(tmp_path, marker, capsys, amass_root, small_run):
    hostile = _hostile(tmp_path)
    data = ["--dataset", "amass", "--amass-root", str(amass_root), "--body-model", str(hostile)]
    message = f"refusing to load {RUNSTRING}"
    refused(train_cli.main, [*data, "--quiet", "--out", str(tmp_path / "run")], capsys, message)
    refused(eval_cli.main, ["--checkpoint", str(small_run), *data], capsys, message)
    query = tmp_path / "q.obj"
    from warpshape.mesh import save_mesh

    v = np.load(small_run.parent / "tiny.npz")
    save_mesh(query, v["vertices"][0], v["faces"])
    refused(retrieve_cli.main, ["--checkpoint", str(small_run), "--query", str(query), "--by", "pose", *data], capsys, message)
    refused(experiment_cli.main, ["table1", *data, "--out", str(tmp_path / "exp")], capsys, message)
    assert not (tmp_path / "run").exists() and not (tmp_path / "exp").exists()


def test_mano_and_smal_files(tmp_path, marker, capsys, monkeypatch):
    message = f"refusing to load {RUNSTRING}"
    out = ["--quiet", "--out", str(tmp_path / "run")]
    right = _hostile(tmp_path, "MANO_RIGHT.pkl")
    refused(train_cli.main, ["--dataset", "mano", "--mano-model", str(right), *out], capsys, message)
    good = tmp_path / "good" / "MANO_RIGHT.pkl"
    write_body_model(good, body_model_arrays("mano", num_vertices=100))
    left = _hostile(tmp_path, "MANO_LEFT.pkl")
    refused(train_cli.main, ["--dataset", "mano", "--mano-model", str(good), "--mano-left-model", str(left), *out],
            capsys, message)
    smal = _hostile(tmp_path, "smal_CVPR2017.pkl")
    refused(train_cli.main, ["--dataset", "smal", "--smal-model", str(smal), *out], capsys, message)
    monkeypatch.setenv("WARPSHAPE_SMAL_MODEL", str(smal))
    refused(train_cli.main, ["--dataset", "smal", *out], capsys, message)
    assert not (tmp_path / "run").exists()


def test_the_smal_data_file_beside_the_model(tmp_path, marker, capsys):
    from test_datasets import fake_smal  # noqa: F401  (the fixture's writer, called below)

    arrays = body_model_arrays("mano", num_vertices=80, seed=2)  # any SMPL-family structure poses
    folder = tmp_path / "smal"
    write_body_model(folder / "smal_CVPR2017.pkl", arrays)
    _hostile(folder.parent, "x.pkl").rename(folder / "smal_CVPR2017_data.pkl")
    with pytest.raises(ValueError, match=rf"smal_CVPR2017_data\.pkl: refusing to load {RUNSTRING}"):
        load("smal", smal_model=str(folder / "smal_CVPR2017.pkl"), num_shapes=5, num_poses=2, quiet=True)


def test_a_checkpoint_naming_a_hostile_model_file(tmp_path, marker, capsys, amass_root, small_run):
    """A checkpoint's data recipe that names a model file: the command says which file it reads, and
    reads it through the same reader."""
    hostile = _hostile(tmp_path)
    ckpt = torch.load(small_run / "checkpoint.pt", weights_only=True)
    ckpt["dataset"] = {"name": "amass", "options": {"root": str(amass_root), "body_model": str(hostile)}}
    torch.save(ckpt, tmp_path / "named.pt")
    with pytest.raises(SystemExit) as e:
        eval_cli.main(["--checkpoint", str(tmp_path / "named.pt")])
    said, refusal = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2
    assert said == (f"warpshape-eval: {tmp_path / 'named.pt'}: its data reads the model file {hostile} (body_model; "
                    "arrays only, as every model file is read)")
    assert f"{hostile}: refusing to load {RUNSTRING}" in refusal


def test_an_npz_that_numpy_takes_for_a_pickle_is_never_advised_to_be_unpickled(tmp_path, capsys):
    junk = tmp_path / "SMPLH_MALE.npz"
    junk.write_bytes(pickle.dumps({"v_template": 1}))
    with pytest.raises(ValueError, match=r"SMPLH_MALE\.npz: cannot read the model file: not an \.npz archive") as e:
        read_model_file(junk)
    assert "allow_pickle" not in str(e.value)
    rng = np.random.default_rng(0)
    (tmp_path / "random.npz").write_bytes(rng.bytes(4096))
    with pytest.raises(ValueError) as e:
        read_model_file(tmp_path / "random.npz")
    assert "allow_pickle" not in str(e.value)



def test_crafted_sparse_matrices_and_shapes_of_values_are_one_line(tmp_path):
    """A regressor whose indices point outside it (SciPy's own conversion would write there), values that
    contain themselves or nest without end: each one line, naming the file."""
    import scipy.sparse as sp

    def written(name, value):
        path = tmp_path / name
        path.write_bytes(pickle.dumps(value, protocol=2))
        return path

    cases = []
    for fmt, make in (("CSR", sp.csr_matrix), ("CSC", sp.csc_matrix)):
        for bad in (10**9, -1):
            m = make((np.array([1.0]), np.array([0]), np.array([0, 1, 1, 1][: 3 if fmt == "CSR" else 4])),
                     shape=(2, 3))
            m.indices[:] = bad  # SciPy checks at construction only
            cases.append((written(f"{fmt}{bad}.pkl", {"J_regressor": m}),
                          f"a {fmt} matrix whose index arrays do not describe one of shape (2, 3)"))
    m = sp.coo_matrix((np.array([1.0]), (np.array([0]), np.array([0]))), shape=(2, 3))
    m.coords[0][:] = 5
    cases.append((written("coo.pkl", {"J_regressor": m}), "a COO matrix whose indices do not fit its shape (2, 3)"))
    loop = []
    loop.append(loop)
    cases.append((written("loop.pkl", {"v_template": loop}), "'v_template' holds nested lists that contain themselves"))
    cases.append((written("loop_dict.pkl", {"v_template": {"x": loop}}), "a value that contains itself"))
    deep = {}
    for _ in range(90):
        deep = {"k": deep}
    cases.append((written("deep.pkl", {"v_template": deep}), "values nested over"))
    for path, message in cases:
        with pytest.raises(ValueError) as e:
            read_model_file(path)
        assert str(e.value).startswith(str(path)) and message in str(e.value) and "\n" not in str(e.value), e.value


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
