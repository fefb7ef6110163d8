"""PyTorch interface: the exact Ferrari–Canny Q and its gradient on ``torch.Tensor`` inputs.

Install with ``pip install 'jaxgws[torch]'``; ``import jaxgws`` alone never imports torch. ::

    import jaxgws.torch as gt
    q = gt.ferrari_canny(contacts, normals, com, mu=0.3)   # torch (..., n, 3) -> (...)
    q.sum().backward()                                     # contacts.grad, normals.grad, com.grad

Tensors cross to JAX and back by DLPack, without copies where the memory layout allows (CPU
tensors; CUDA tensors when JAX has the GPU too). Without gradients the call is
:func:`jaxgws.quality` itself. When an input requires a gradient, one compiled JAX
program solves the batch and keeps the VJP of Q (the envelope-theorem gradient of the JAX API,
which needs no differentiation through the solver's iterations); ``backward`` runs that VJP.
Inputs are validated by the JAX API's own functions, so the errors are the same.

float64 tensors need JAX's 64-bit mode (``jax.config.update("jax_enable_x64", True)``); without
it JAX would compute in float32.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import torch

from jaxgws.grasp import make_grasp
from jaxgws.solver import SolverOptions
from jaxgws.solver import quality as jax_quality
from jaxgws.solver.norms import as_contact_model, as_norm
from jaxgws.solver.xla_options import options_for

if not hasattr(torch, "autograd"):
    # Running a script from inside jaxgws/ puts this file first on sys.path as "torch".
    raise ImportError(
        "jaxgws.torch found itself instead of PyTorch: the jaxgws/ folder is on sys.path; "
        "run from elsewhere or with `python -m`"
    )

_NAMES = ("contacts", "normals", "com", "mu", "torque_scale", "torsion")


class QualityResult(NamedTuple):
    """Ferrari–Canny quality of a batch with batch shape ``B``, as torch tensors.

    Attributes:
      q: ``B`` quality Q (0 when not force closure); differentiable.
      direction: ``B + (6,)`` unit direction ``u*`` with ``h(u*) = Q``.
      force_closure: ``B`` bool, whether the grasp is force closure (``Q > 0``).
    """

    q: torch.Tensor
    direction: torch.Tensor
    force_closure: torch.Tensor


class _Spec(NamedTuple):
    """The static part of one call: options, the JAX device, which inputs are differentiated."""

    norm: str
    contact_model: str
    options: SolverOptions | None
    device: Any  # jax.Device
    wrt: tuple[bool, ...]  # per input of _NAMES


def _torch_device(values: tuple) -> torch.device:
    """The one device of the tensor inputs (CPU when none is a tensor)."""
    device = None
    for name, x in zip(_NAMES, values, strict=True):
        if isinstance(x, torch.Tensor):
            if device is None:
                device = x.device
            elif x.device != device:
                raise ValueError(f"{name} is on {x.device} but an earlier tensor is on {device}")
    return torch.device("cpu") if device is None else device


def _jax_device(device: torch.device) -> jax.Device:
    if device.type == "cpu":
        return jax.devices("cpu")[0]
    if device.type == "cuda":
        try:
            gpus = jax.devices("gpu")
        except RuntimeError as err:
            raise ValueError(
                f"tensors on {device} need JAX with a GPU (pip install 'jaxgws[cuda]'); "
                "or move them to the CPU"
            ) from err
        index = torch.cuda.current_device() if device.index is None else device.index
        for d in gpus:
            if d.local_hardware_id == index:
                return d
        raise ValueError(f"JAX sees no GPU with index {index} for tensors on {device}")
    raise ValueError(f"tensors on {device} are not supported: use the CPU or CUDA")


def to_jax(name: str, x: Any) -> Any:
    """A tensor as a JAX array sharing its memory where possible; other values unchanged."""
    if not isinstance(x, torch.Tensor):
        return x
    t = x.detach()
    if t.dtype == torch.float64 and not jax.config.jax_enable_x64:
        raise TypeError(
            f"{name} is float64 but JAX's 64-bit mode is off: call "
            "jax.config.update('jax_enable_x64', True) first, or pass float32 tensors"
        )
    if t.is_complex():
        t = t.resolve_conj()
    # DLPack carries plain strided memory only: no lazy negation, row-major strides.
    t = t.resolve_neg().contiguous()
    try:
        return jax.dlpack.from_dlpack(t)
    except (TypeError, BufferError, RuntimeError) as err:
        raise TypeError(f"{name} of dtype {t.dtype} cannot be passed to JAX: {err}") from err


def to_torch(x: jax.Array, device: jax.Device) -> torch.Tensor:
    """A JAX array as a tensor on ``device`` sharing its memory (moved there first if needed)."""
    if x.devices() != {device}:
        x = jax.device_put(x, device)
    return torch.from_dlpack(x)


def _on_device(x: Any, device: jax.Device) -> jax.Array:
    return jax.device_put(jnp.asarray(x), device)


def _validate(arrays: tuple, norm: str, contact_model: str) -> None:
    """The JAX API's checks on concrete inputs, before they are traced (where they cannot run)."""
    as_norm(norm)
    contacts, normals, com, mu, torque_scale, torsion = arrays
    as_contact_model(contact_model).check_torsion(torsion)
    make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=torsion)


@functools.cache
def _vjp_program(spec: _Spec):
    """A jitted ``arrays -> (q, direction, force_closure, vjp)``: one solve with the VJP of q."""

    def forward(*arrays):
        def q_of(*wrt_arrays):
            it = iter(wrt_arrays)
            full = [next(it) if w else a for a, w in zip(arrays, spec.wrt, strict=True)]
            res = jax_quality(
                full[0],
                full[1],
                full[2],
                mu=full[3],
                torque_scale=full[4],
                torsion=full[5],
                norm=spec.norm,
                contact_model=spec.contact_model,
                options=spec.options,
            )
            return res.q, (res.direction, res.force_closure)

        primals = [a for a, w in zip(arrays, spec.wrt, strict=True) if w]
        q, vjp, (direction, closure) = jax.vjp(q_of, *primals, has_aux=True)
        return q, direction, closure, vjp

    return jax.jit(forward, compiler_options=options_for(spec.device.platform))


@functools.cache
def _backward_program(platform: str):
    return jax.jit(lambda vjp, cotangent: vjp(cotangent), compiler_options=options_for(platform))


class _Quality(torch.autograd.Function):
    """Q of a batch with the JAX VJP as its backward (inputs in the order of ``_NAMES``)."""

    @staticmethod
    def forward(ctx, spec: _Spec, arrays: tuple, *tensors):
        _validate(arrays, spec.norm, spec.contact_model)
        placed = tuple(_on_device(a, spec.device) for a in arrays)
        q, direction, closure, vjp = _vjp_program(spec)(*placed)
        ctx.spec, ctx.vjp = spec, vjp
        # Saved so that autograd refuses a backward after an in-place change of an input, whose
        # memory the JAX residuals may share.
        ctx.save_for_backward(*[t for t in tensors if isinstance(t, torch.Tensor)])
        out = tuple(to_torch(x, spec.device) for x in (q, direction, closure))
        ctx.mark_non_differentiable(out[1], out[2])
        return out

    @staticmethod
    def backward(ctx, grad_q, grad_direction, grad_closure):
        ctx.saved_tensors  # noqa: B018 (raises if an input was modified in place)
        spec = ctx.spec
        cotangent = _on_device(to_jax("grad", grad_q), spec.device)
        grads = iter(_backward_program(spec.device.platform)(ctx.vjp, cotangent))
        out = [to_torch(next(grads), spec.device) if w else None for w in spec.wrt]
        return (None, None, *out)


def quality(
    contacts: torch.Tensor,
    normals: torch.Tensor,
    com: torch.Tensor,
    *,
    mu: float | torch.Tensor,
    norm: str = "linf",
    torque_scale: float | torch.Tensor = 1.0,
    contact_model: str = "hard",
    torsion: float | torch.Tensor = 0.0,
    options: SolverOptions | None = None,
) -> QualityResult:
    """Ferrari–Canny quality of torch tensors, for any batch shape ``B``; see
    :func:`jaxgws.quality` for the arguments.

    Args:
      contacts: ``B + (n, 3)`` contact points (m), ``n >= 2``.
      normals: ``B + (n, 3)`` inward surface normals (normalised here).
      com: ``(3,)`` or ``B + (3,)`` centre of mass.
      mu: friction coefficient, scalar or ``B``.
      norm: ``"linf"`` or ``"l1"``.
      torque_scale: lam in ``w = (f, lam (p - com) x f)`` (1/m), scalar or ``B``.
      contact_model: ``"hard"`` or ``"soft"``.
      torsion: torsional coefficient gamma (m) of soft fingers.
      options: solver options.

    All tensors must be on one device (CPU, or CUDA when JAX has the GPU). ``q`` is differentiable
    with respect to every floating-point tensor input that requires a gradient.

    Returns:
      :class:`QualityResult` of tensors on the inputs' device, ``q`` in the inputs' dtype.
    """
    values = (contacts, normals, com, mu, torque_scale, torsion)
    device = _jax_device(_torch_device(values))
    arrays = tuple(to_jax(name, x) for name, x in zip(_NAMES, values, strict=True))
    wrt = tuple(isinstance(x, torch.Tensor) and x.requires_grad for x in values)
    if torch.is_grad_enabled() and any(wrt):
        spec = _Spec(norm, contact_model, options, device, wrt)
        return QualityResult(*_Quality.apply(spec, arrays, *values))
    res = jax_quality(
        arrays[0],
        arrays[1],
        arrays[2],
        mu=arrays[3],
        norm=norm,
        torque_scale=arrays[4],
        contact_model=contact_model,
        torsion=arrays[5],
        options=options,
        devices=jax.local_devices(backend=device.platform),
    )
    return QualityResult(*(to_torch(x, device) for x in res))


def ferrari_canny(
    contacts: torch.Tensor,
    normals: torch.Tensor,
    com: torch.Tensor,
    *,
    mu: float | torch.Tensor,
    norm: str = "linf",
    torque_scale: float | torch.Tensor = 1.0,
    contact_model: str = "hard",
    torsion: float | torch.Tensor = 0.0,
    options: SolverOptions | None = None,
) -> torch.Tensor:
    """Ferrari–Canny Q with the batch shape ``B`` of the input, as a differentiable tensor; see
    :func:`quality`."""
    return quality(
        contacts,
        normals,
        com,
        mu=mu,
        norm=norm,
        torque_scale=torque_scale,
        contact_model=contact_model,
        torsion=torsion,
        options=options,
    ).q
