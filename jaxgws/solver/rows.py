"""Chunked loops over gathered rows: the batched program runs every stage on fixed chunks of the
rows still open, so that finished rows cost nothing."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Rows per chunk of each stage on one device. Seeds: the scoring's intermediates (chunk, ~1300
# directions, n) then stay in cache. Descent: one row per start; a piece's last chunk is padded,
# and with 512 rows the second round's few starts ran a whole chunk (sampled candidates 14% slower).
SEED_CHUNK = 128


DESCENT_CHUNK = 128


REFINE_CHUNK = 128


def _pow2(size: int) -> int:
    return 1 << max(size - 1, 0).bit_length()


def _chunk(rows: int, chunk: int) -> int:
    """The chunk size for ``rows`` rows: ``chunk``, or fewer for a short batch."""
    return max(min(chunk, _pow2(rows)), 1)


def _in_chunks(fn, arrays, chunk: int):
    """``fn`` on every ``chunk`` rows of ``arrays`` in turn (``lax.map``): intermediates of one
    chunk stay in cache. The rows must be a multiple of ``chunk`` (or fewer)."""
    rows = jax.tree_util.tree_leaves(arrays)[0].shape[0]
    if rows <= chunk:
        return fn(arrays)
    split = jax.tree_util.tree_map(
        lambda x: x.reshape((rows // chunk, chunk) + x.shape[1:]), arrays
    )
    out = jax.lax.map(fn, split)
    return jax.tree_util.tree_map(lambda y: y.reshape((rows,) + y.shape[2:]), out)


def _compact(mask: jax.Array, chunk: int) -> tuple[jax.Array, jax.Array]:
    """The indices of the true rows of ``mask`` ``(r,)`` in order, then ``r`` up to a multiple of
    ``chunk`` (out of range: gathers clip it, scatters drop it), and their count."""
    r = mask.shape[0]
    size = -(-r // chunk) * chunk
    pos = jnp.cumsum(mask.astype(jnp.int32)) - 1
    slot = jnp.where(mask, pos, size)
    index = jnp.full(size, r, jnp.int32).at[slot].set(jnp.arange(r, dtype=jnp.int32), mode="drop")
    return index, pos[-1] + 1


def _over_open(index: jax.Array, count: jax.Array, chunk: int, body, state):
    """``state`` (a pytree of row arrays) after ``body(rows, part)`` on every chunk of the rows
    ``index`` lists that holds one of its first ``count``, in order; the chunks after those are
    skipped. ``rows``: ``(chunk,)`` row indices, ``part``: their rows of ``state``; ``body``
    returns their new values. Each chunk's rows are gathered and written back in place, so the
    work follows ``count``, not the batch (rows past ``count`` are computed, on clipped indices,
    and dropped)."""

    def step(i, state):
        rows = jax.lax.dynamic_slice_in_dim(index, i * chunk, chunk)
        new = body(rows, _take(state, rows))
        return _put(state, rows, jax.tree_util.tree_map(lambda x, v: v.astype(x.dtype), state, new))

    return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, step, state)


def _take(tree, rows: jax.Array):
    """The ``rows`` of every leaf of ``tree`` (an index past the end reads the last row)."""
    return jax.tree_util.tree_map(lambda x: jnp.take(x, rows, axis=0, mode="clip"), tree)


def _put(tree, rows: jax.Array, values):
    """``tree`` with ``values`` written at ``rows`` (indices past the end are dropped)."""
    return jax.tree_util.tree_map(lambda x, v: x.at[rows].set(v, mode="drop"), tree, values)
