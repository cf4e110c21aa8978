"""Checkpoints: a round trip with typed PRNG keys, and every way a checkpoint can be bad."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.checkpoint import CheckpointError, load_checkpoint, read_header, save_checkpoint


def _tree(seed):
    k = jax.random.key(seed)
    return {"w": jax.random.normal(k, (3, 4)), "n": jnp.arange(5, dtype=jnp.int32),
            "key": jax.random.split(k, 2), "flag": jnp.ones((), bool)}


def test_round_trip_with_keys_and_header(tmp_path):
    tree = _tree(0)
    path = save_checkpoint(tmp_path / "ck", tree, {"algorithm": "vm3ac", "step": 7})
    assert path == tmp_path / "ck.json"
    header = read_header(tmp_path / "ck")
    assert header["format"] == 1 and header["step"] == 7 and len(header["sha256"]) == 64
    loaded, h2 = load_checkpoint(tmp_path / "ck.eqx", _tree(1), {"algorithm": "vm3ac"})
    assert h2 == header
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(loaded), strict=True):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The keys come back as typed keys that draw the same numbers.
    assert np.array_equal(jax.random.normal(loaded["key"][0], (2,)),
                          jax.random.normal(tree["key"][0], (2,)))
    # Loading into shapes only (jax.eval_shape) computes nothing and gives the same arrays.
    shaped, _ = load_checkpoint(tmp_path / "ck", jax.eval_shape(lambda: _tree(3)))
    np.testing.assert_array_equal(shaped["w"], tree["w"])
    # Overwriting replaces both files; no temporary file is left behind.
    save_checkpoint(tmp_path / "ck", _tree(2), {"algorithm": "vm3ac", "step": 8})
    assert read_header(tmp_path / "ck")["step"] == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.eqx", "ck.json"]


def test_bad_checkpoints(tmp_path):
    save_checkpoint(tmp_path / "ck", _tree(0), {"algorithm": "vm3ac"})
    like = _tree(1)
    with pytest.raises(CheckpointError, match="algorithm"):
        load_checkpoint(tmp_path / "ck", like, {"algorithm": "masac"})
    with pytest.raises(CheckpointError, match="does not fit"):
        load_checkpoint(tmp_path / "ck", {**like, "w": jnp.zeros((5, 4))})
    raw = bytearray((tmp_path / "ck.eqx").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "ck.eqx").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(tmp_path / "ck", like)
    (tmp_path / "ck.eqx").unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(tmp_path / "ck", like)
    header = json.loads((tmp_path / "ck.json").read_text())
    (tmp_path / "ck.json").write_text(json.dumps({**header, "format": 99}))
    with pytest.raises(CheckpointError, match="format"):
        read_header(tmp_path / "ck")
    (tmp_path / "ck.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="JSON"):
        read_header(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing", like)
