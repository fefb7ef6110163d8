"""The exact solver on certified sets of the grasps users score: antipodal, soft fingers (two: a
parallel jaw; three and four), L1, torque scale 1e-3 and 10 (``tests/data/make_sets.py``, README
there)."""

import jax
import numpy as np
import pytest
from conftest import load_certified

from jaxgws import quality

SETS = [
    "035_power_drill_n4_linf_ts1_antipodal",
    "006_mustard_bottle_n2_linf_ts1_soft",
    "035_power_drill_n4_l1_ts1_antipodal",
    "011_banana_n3_linf_ts0.001_antipodal",
    "035_power_drill_n4_linf_ts10_antipodal",
    "011_banana_n3_linf_ts1_soft",
    "021_bleach_cleanser_n4_l1_ts1_soft",
]
# Soft L1 with 4 contacts in float64 is test_polish's program (sugar box), in float32 a program of
# its own (~11 s to compile on one core): its float32 flags were checked once, not in the suite.
FLOAT32_SETS = [name for name in SETS if name != "021_bleach_cleanser_n4_l1_ts1_soft"]


# Certified grasps scored in the same batch as a set (one program): three antipodal drill grasps
# (seed 5 of the pool) whose wide first descent steps once left Q 1.7-3.0% high.
EXTRA = {"035_power_drill_n4_linf_ts1_antipodal": "antipodal_misses"}


def _load(name: str) -> dict:
    d = load_certified(name)
    if name in EXTRA:
        extra = load_certified(EXTRA[name])
        for key in ("contacts", "normals", "q_lower", "q_upper"):
            d[key] = np.concatenate([d[key], extra[key]])
    return d


def _kwargs(d: dict, dtype=np.float64) -> dict:
    kw = dict(
        mu=dtype(d["mu"]),
        torque_scale=dtype(d["torque_scale"]),
        norm=str(d["norm"]),
        contact_model=str(d["contact_model"]),
    )
    if kw["contact_model"] == "soft":
        kw["torsion"] = dtype(d["torsion"])
    return kw


def _all(d: dict, dtype=np.float64):
    """Force-closure then non-force-closure grasps of a set, in one batch (one program)."""
    c = np.concatenate([d["contacts"], d["nonfc_contacts"]]).astype(dtype)
    n = np.concatenate([d["normals"], d["nonfc_normals"]]).astype(dtype)
    return c, n, d["com"].astype(dtype)


def _check_accuracy(q: np.ndarray, d: dict) -> None:
    k = len(d["q_upper"])
    fc, nonfc = q[:k], q[k:]
    assert np.all(fc >= d["q_lower"] * (1 - 1e-9)), "q below the certified lower bound"
    # q >= Q, so the error (q - Q)/Q lies between (q - upper)/upper and (q - lower)/lower, which
    # differ by the bracket's gap (3e-8 .. 1e-6, README): the median is checked on the first (a
    # failure proves an error), 1e-3 and 1e-2 on the second (a pass proves them).
    rel = np.maximum(fc - d["q_upper"], 0.0) / d["q_upper"]
    most = (fc - d["q_lower"]) / d["q_lower"]
    assert np.median(rel) <= 1e-6, f"median relative error {np.median(rel):.2e}"
    assert np.mean(most <= 1e-3) >= 0.995, f"{np.sum(most > 1e-3)} maybe beyond 1e-3"
    assert most.max() <= 1e-2, f"max relative error up to {most.max():.2e}"
    assert np.all(nonfc == 0.0), "a grasp that is not force closure got Q > 0"


@pytest.mark.parametrize("name", SETS)
def test_user_sets_float64(name):
    d = _load(name)
    res = quality(*_all(d), **_kwargs(d))
    _check_accuracy(np.asarray(res.q), d)
    k = len(d["q_upper"])
    assert np.all(np.asarray(res.force_closure) == (np.arange(len(res.q)) < k))


@pytest.mark.parametrize("name", FLOAT32_SETS)
def test_user_sets_float32_flags_match_float64(name):
    """float32 cannot resolve Q to 1e-6, but its force-closure flags are float64's."""
    d = _load(name)
    res = quality(*_all(d, np.float32), **_kwargs(d, np.float32))
    assert np.asarray(res.q).dtype == np.float32
    k = len(d["q_upper"])
    np.testing.assert_array_equal(np.asarray(res.force_closure), np.arange(len(res.q)) < k)


@pytest.mark.parametrize(
    "name", ["011_banana_n3_linf_ts0.001_antipodal", "035_power_drill_n4_linf_ts1_antipodal"]
)
def test_user_sets_under_jit(name):
    """The traced program (one program, every polish) meets the same targets."""
    d = _load(name)
    kw = _kwargs(d)
    c, n, com = _all(d)
    q = jax.jit(lambda c, n: quality(c, n, com, **kw).q)(c, n)
    _check_accuracy(np.asarray(q), d)
