"""The PyTorch interface against the JAX API, the certified YCB intervals and finite differences.

Batches are sized so that the file compiles few programs: every value call is on 9-16 banana
grasps (the staged solver's 16-grasp programs, one set per dtype), the JAX gradient is
test_quality.py's call (shared through the compilation cache when that file compiled it first), and
every torch call that needs a gradient uses one shape: three banana grasps with contacts, normals
and com differentiated.
"""

import ast
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_certified

torch = pytest.importorskip("torch")

import jaxgws  # noqa: E402
import jaxgws.torch as gt  # noqa: E402

MU = 0.3


@pytest.fixture(scope="module")
def banana() -> dict:
    return load_certified("011_banana_n3_linf_ts1")


def _grad_inputs(banana: dict) -> tuple:
    """Three banana grasps as float64 tensors requiring gradients, com per grasp ``(3, 3)``:
    the one gradient shape."""
    com = np.broadcast_to(banana["com"], (3, 3))
    return tuple(
        torch.tensor(x, dtype=torch.float64, requires_grad=True)
        for x in (banana["contacts"][:3], banana["normals"][:3], com)
    )


def test_import_jaxgws_does_not_import_torch():
    """No module but jaxgws/torch.py names torch, and importing jaxgws leaves it unloaded."""
    root = pathlib.Path(jaxgws.__file__).parent
    for path in root.glob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        assert ("torch" in names) == (path.name == "torch.py"), path.name
    code = "import sys, jaxgws; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_torch_name_is_pytorch():
    """Inside jaxgws.torch, ``torch`` is PyTorch, not the module itself."""
    assert gt.torch is torch and hasattr(gt.torch, "autograd")
    assert gt.__name__ == "jaxgws.torch"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_values_equal_jax_and_certified(banana, dtype):
    """A (4, 4) batch: the same q, direction and closure as the JAX call, q in its interval."""
    np_dtype = np.float64 if dtype == torch.float64 else np.float32
    c = banana["contacts"][:16].astype(np_dtype)
    n = banana["normals"][:16].astype(np_dtype)
    com = banana["com"].astype(np_dtype)
    res = gt.quality(
        torch.from_numpy(c.reshape(4, 4, 3, 3)),
        torch.from_numpy(n.reshape(4, 4, 3, 3)),
        torch.from_numpy(com),
        mu=MU,
    )
    ref = jaxgws.quality(c, n, com, mu=MU)
    assert isinstance(res.q, torch.Tensor) and res.q.shape == (4, 4) and res.q.dtype == dtype
    assert res.direction.shape == (4, 4, 6) and res.force_closure.dtype == torch.bool
    rtol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(res.q.numpy().ravel(), np.asarray(ref.q), rtol=rtol)
    np.testing.assert_allclose(
        res.direction.numpy().reshape(16, 6), np.asarray(ref.direction), atol=1e-4
    )
    np.testing.assert_array_equal(res.force_closure.numpy().ravel(), np.asarray(ref.force_closure))
    rel = np.abs(res.q.numpy().ravel() - banana["q_upper"][:16]) / banana["q_upper"][:16]
    assert rel.max() <= (1e-6 if dtype == torch.float64 else 1e-2)


def test_gradients_equal_jax_and_finite_differences(banana):
    c, n, com = _grad_inputs(banana)
    q = gt.ferrari_canny(c, n, com, mu=MU)
    assert q.requires_grad and q.shape == (3,)
    # The gradient path solves in one program: q in the certified intervals.
    rel = np.abs(q.detach().numpy() - banana["q_upper"][:3]) / banana["q_upper"][:3]
    assert rel.max() <= 1e-6
    q.sum().backward()
    assert all(torch.isfinite(t.grad).all() and t.grad.abs().max() > 0 for t in (c, n, com))
    # The JAX API's gradient of grasp 0 (the same call as test_quality.py's gradient test).
    c0, n0 = banana["contacts"][0], banana["normals"][0]
    jax_grad = jax.grad(lambda p: jaxgws.ferrari_canny(p, n0, banana["com"], mu=MU))(
        jnp.asarray(c0)
    )
    np.testing.assert_allclose(c.grad[0].numpy(), np.asarray(jax_grad), rtol=1e-8, atol=1e-14)
    # Central differences along two random directions per grasp in (contacts, normals, com):
    # one staged call on 12 grasps.
    x = np.concatenate([t.detach().numpy().reshape(3, -1) for t in (c, n, com)], axis=1)
    grad = np.concatenate([t.grad.numpy().reshape(3, -1) for t in (c, n, com)], axis=1)
    d = np.random.default_rng(0).normal(size=(3, 2, 21))
    step = 1e-6
    pts = np.stack([x[:, None] + step * d, x[:, None] - step * d]).reshape(12, 21)
    with torch.no_grad():
        qs = gt.ferrari_canny(
            torch.from_numpy(pts[:, :9].reshape(12, 3, 3)),
            torch.from_numpy(pts[:, 9:18].reshape(12, 3, 3)),
            torch.from_numpy(pts[:, 18:]),
            mu=MU,
        ).numpy()
    qs = qs.reshape(2, 3, 2)
    fd = (qs[0] - qs[1]) / (2 * step)
    analytic = np.einsum("kd,kjd->kj", grad, d)
    np.testing.assert_allclose(analytic, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_gradcheck_float64(banana):
    c, n, com = _grad_inputs(banana)

    def q_of(c, n, com):
        return gt.ferrari_canny(c, n, com, mu=MU)

    assert torch.autograd.gradcheck(q_of, (c, n, com), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_dlpack_shares_memory():
    x = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    a = gt.to_jax("contacts", x)
    assert a.unsafe_buffer_pointer() == x.data_ptr()
    back = gt.to_torch(a, jax.devices("cpu")[0])
    assert back.data_ptr() == x.data_ptr()
    # A transposed view has no row-major layout and is copied once.
    t = x.T
    np.testing.assert_array_equal(np.asarray(gt.to_jax("contacts", t)), t.numpy())


def test_in_place_change_before_backward_raises(banana):
    c, n, com = _grad_inputs(banana)
    q = gt.ferrari_canny(c, n, com, mu=MU)
    with torch.no_grad():
        c.add_(1e-3)
    with pytest.raises(RuntimeError, match="inplace"):
        q.sum().backward()


def _valid() -> dict:
    return dict(contacts=np.eye(4, 3), normals=-np.eye(4, 3) + 0.1, com=np.zeros(3), mu=MU)


BAD = [
    dict(contacts=np.zeros((4, 2))),
    dict(contacts=np.zeros((1, 3))),
    dict(normals=np.zeros((4, 3))),
    dict(normals=np.ones((3, 3))),
    dict(com=np.zeros(2)),
    dict(mu=0.0),
    dict(torque_scale=-1.0),
    dict(norm="l2"),
    dict(contact_model="sticky"),
    dict(torsion=0.1),
    dict(contacts=np.full((4, 3), np.nan)),
    dict(com=np.array([0.0, np.inf, 0.0])),
    dict(normals=np.ones((4, 3), bool)),
    dict(contacts=np.ones((4, 3), complex)),
]


def _error(fn, args: dict) -> BaseException:
    args = dict(args)
    with pytest.raises((TypeError, ValueError)) as info:
        fn(args.pop("contacts"), args.pop("normals"), args.pop("com"), **args)
    return info.value


@pytest.mark.parametrize("requires_grad", [False, True])
@pytest.mark.parametrize("change", BAD)
def test_bad_tensors_give_the_jax_errors(change, requires_grad):
    """The same exception type and message as the JAX API on the same arrays, with and without
    gradients (the gradient path validates before it traces)."""
    args = {**_valid(), **change}
    expected = _error(jaxgws.ferrari_canny, args)

    def tensor(k, v):
        if not isinstance(v, np.ndarray):
            return v
        t = torch.from_numpy(v)
        return t.requires_grad_() if requires_grad and t.is_floating_point() else t

    got = _error(gt.ferrari_canny, {k: tensor(k, v) for k, v in args.items()})
    assert type(got) is type(expected) and str(got) == str(expected)


def test_integer_tensors_behave_as_in_jax(banana):
    """Integer tensors are cast to float as the JAX API casts them (torch itself refuses
    requires_grad on them, so they never take the gradient path)."""
    with pytest.raises(RuntimeError):
        torch.ones(3, dtype=torch.int64).requires_grad_()
    # Banana grasps in whole millimetres: the 16-grasp programs of the float64 value test.
    c = np.round(1000 * banana["contacts"][:16]).astype(np.int64)
    com = np.round(1000 * banana["com"]).astype(np.int32)
    n = torch.from_numpy(banana["normals"][:16])
    got = gt.ferrari_canny(torch.from_numpy(c), n, torch.from_numpy(com), mu=MU)
    want = np.asarray(jaxgws.ferrari_canny(c, banana["normals"][:16], com, mu=MU))
    assert got.dtype == torch.float64 and not got.requires_grad and np.count_nonzero(want) > 0
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


def test_float64_without_x64_is_refused():
    x = torch.zeros(4, 3, dtype=torch.float64)
    with jax.enable_x64(False), pytest.raises(TypeError, match="contacts is float64"):
        gt.ferrari_canny(x, x, torch.zeros(3), mu=MU)


def test_tensors_on_two_devices_are_refused():
    meta = torch.zeros(4, 3, device="meta")
    with pytest.raises(ValueError, match="normals is on meta"):
        gt.ferrari_canny(torch.zeros(4, 3), meta, torch.zeros(3), mu=MU)


@pytest.mark.skipif(
    not torch.cuda.is_available() or jax.default_backend() != "gpu",
    reason="needs CUDA in both torch and JAX",
)
def test_cuda_values_and_gradients(banana):
    c, n, com = (t.detach().cuda().requires_grad_() for t in _grad_inputs(banana))
    q = gt.ferrari_canny(c, n, com, mu=MU)
    assert q.device == c.device
    q.sum().backward()
    assert c.grad.device == c.device
    want = jaxgws.ferrari_canny(*(t.detach().cpu().numpy() for t in (c, n, com)), mu=MU)
    np.testing.assert_allclose(q.detach().cpu().numpy(), np.asarray(want), rtol=1e-9)
