"""Where one step of the hand synthesis loop spends its time, piece by piece.

For each hand, on one object, ``batch * starts`` starting hands (the loop's own starts): every
piece of the loop's step jitted on its own, vmapped over the hands, with its gradient where the
step differentiates it (``value_and_grad`` of a fixed random weighting of its outputs), timed
after compilation as the median CPU time (``time.process_time``: both cores summed) of
``--repeat`` calls, per hand and step. Then the whole compiled loop (``lax.scan`` of ``steps``)
per hand-step, for the frictionless and the exact-Q energy. Pieces: the kinematics + wrist pose;
the contact spheres' field query (7 channels; their penetration reuses its distances); the
penetration term over the other covering spheres (distance channel); the patch centres; the
whole energy of the frictionless and exact phases; one exact solve (all hands at once; the
exact phase runs one per ``exact_every`` steps); the Adam update.
Writes ``benchmarks/results/hand_loop_profile.md``.
Run: ``python benchmarks/hand_loop_profile.py [--hands allegro parallel-jaw]``.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from hand_synthesis import RESULTS, machine  # noqa: E402

from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.hands import HandSynthesisOptions, load  # noqa: E402
from jaxgws.hands import loop as L  # noqa: E402
from jaxgws.hands.energy import EXACT_Q, FRICTIONLESS  # noqa: E402
from jaxgws.hands.field import query, query_distance  # noqa: E402
from jaxgws.hands.kinematics import contact_spheres, geom_frames, sphere_centres  # noqa: E402


def cpu_ms(fn, *args, repeat: int) -> float:
    """Median CPU ms of ``fn(*args)`` after a first (compiling) call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeat):
        t = time.process_time()
        jax.block_until_ready(fn(*args))
        times.append(time.process_time() - t)
    return 1e3 * float(np.median(times))


def _weights(tree, key):
    """Fixed random weights shaped like ``tree``'s leaves (a stand-in cotangent)."""
    leaves = jax.tree_util.tree_leaves(tree)
    keys = jax.random.split(key, len(leaves))
    return [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)]


def pieces(hand, mesh, opts: HandSynthesisOptions, count: int, seed: int):
    """``{piece: jitted function, args}`` of one step's parts over ``count`` hands."""
    field = L._field_cached(mesh, int(opts.nodes))
    grids = L._grids(field)  # as the loop's run builds them
    st = L._static(hand, mesh, opts)
    prm = L._params(L.initial_poses(hand, mesh, count, seed, opts.init_depth), hand)
    key = jax.random.PRNGKey(0)
    frames = jax.vmap(lambda p: geom_frames(hand, L._pose(p, st)))(prm)
    cs = jax.vmap(lambda f: contact_spheres(hand, f))(frames)
    rest = jax.vmap(lambda f: sphere_centres(f, st.rest))(frames)

    # The grids and hand arrays are arguments, not closed-over constants, as in the loop.
    def grad_of(f, x):
        w = _weights(f(x, grids, st), key)  # computed once: constants of the timed program

        def scalar(y, g, s):
            leaves = jax.tree_util.tree_leaves(f(y, g, s))
            return sum(jnp.sum(a * b) for a, b in zip(w, leaves, strict=True))

        return jax.jit(jax.value_and_grad(scalar)), (x, grids, st)

    def fk(p, g, s):
        return jax.vmap(lambda q: geom_frames(hand, L._pose(q, s)))(p)

    def contact_query(x, g, s):
        near = query(g.full, x)
        return near.distance, near.point, near.normal

    def penetration(x, g, s):  # the body spheres besides the contact spheres (queried above)
        return jnp.sum(jnp.maximum(s.rest.radius - query_distance(g.distance, x), 0.0))

    near = query(grids.full, cs)
    gaps = (near.distance - st.contact_radius)[:, st.contact_index]

    def patch(pts, g, s):
        return L.patch_centres(
            pts[:, s.contact_index],
            near.normal[:, s.contact_index],
            gaps,
            s.contact_valid,
            s.patch_width,
        )

    grow = jnp.asarray(1.0)
    u = L._directions(prm, hand, grids, st)

    def energy_frictionless(p, g, s):
        return jnp.sum(jax.vmap(lambda q: L._energy_frictionless(q, grow, hand, g, s, opts))(p)[0])

    def energy_exact(p, g, s):
        return jnp.sum(
            jax.vmap(lambda q, v: L._energy_exact(q, v, grow, hand, g, s, opts))(p, u)[0]
        )

    optimizer = optax.adam(optax.cosine_decay_schedule(opts.lr, opts.steps, alpha=0.2))
    opt_state = optimizer.init(prm)

    @jax.jit
    def adam(g, s, p):
        updates, s = optimizer.update(g, s, p)
        return optax.apply_updates(p, updates), s

    directions = jax.jit(lambda p, g, s: L._directions(p, hand, g, s))
    return {
        "kinematics + wrist": grad_of(fk, prm),
        "contact spheres' field query": grad_of(contact_query, cs),
        "penetration, the other covering spheres": grad_of(penetration, rest),
        "patch centres": grad_of(patch, near.point),
        "energy, frictionless phase (all of the above)": (
            jax.jit(jax.value_and_grad(energy_frictionless)),
            (prm, grids, st),
        ),
        "energy, exact phase (+ envelope)": (
            jax.jit(jax.value_and_grad(energy_exact)),
            (prm, grids, st),
        ),
        "Adam update": (adam, (prm, opt_state, prm)),
        "one exact solve (all hands)": (directions, (prm, grids, st)),
    }, (field, st, prm)


def whole_loop(hand, mesh, opts, energy, inputs, repeat: int) -> float:
    field, st, prm = inputs
    run = L._run_for(hand, opts._replace(starts=1, max_penetration_m=0.0, patch_width=0.0), energy)
    return cpu_ms(run, prm, field, st, repeat=repeat)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--hands", nargs="+", default=["allegro", "parallel-jaw"])
    p.add_argument("--object", default="006_mustard_bottle")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeat", type=int, default=15)
    p.add_argument("--loop-repeat", type=int, default=2)
    p.add_argument("--no-loop", action="store_true", help="skip the whole compiled loops")
    p.add_argument("--note", default="")
    p.add_argument("--out", default=os.path.join(RESULTS, "hand_loop_profile.md"))
    args = p.parse_args()
    opts = HandSynthesisOptions()
    count = args.batch * opts.starts
    mesh = load_mesh(args.object)
    rows = {}
    for name in args.hands:
        hand = load(name)
        fns, inputs = pieces(hand, mesh, opts, count, seed=0)
        rows[name] = {}
        for piece, (fn, fargs) in fns.items():
            ms = cpu_ms(fn, *fargs, repeat=args.repeat) / count
            rows[name][piece] = ms
            print(f"{name:13s} {piece:48s} {1e3 * ms:9.2f} us/hand-step", flush=True)
        if not args.no_loop:
            for energy in (FRICTIONLESS, EXACT_Q):
                ms = whole_loop(hand, mesh, opts, energy, inputs, args.loop_repeat)
                key = f"whole loop, {energy.name} (per hand-step)"
                rows[name][key] = ms / count / opts.steps
                print(f"{name:13s} {key:48s} {1e3 * ms / count / opts.steps:9.2f} us", flush=True)
    lines = [
        "# One step of the hand loop, piece by piece",
        "",
        f"{machine()}; {args.object}, batch {args.batch} x starts {opts.starts} = {count} hands,"
        f" loop defaults ({opts.steps} steps, exact_every {opts.exact_every}, exact_phase"
        f" {opts.exact_phase}). CPU microseconds (time.process_time, both cores) per hand and"
        f" step, median of {args.repeat} calls after compilation; each piece jitted alone with"
        " its gradient (value_and_grad). An exact solve runs once per exact_every steps in the"
        " exact phase. " + args.note,
        "",
        "| piece | " + " | ".join(args.hands) + " |",
        "|---|" + "---|" * len(args.hands),
    ]
    for piece in rows[args.hands[0]]:
        cells = " | ".join(f"{1e3 * rows[h].get(piece, float('nan')):.1f}" for h in args.hands)
        lines.append(f"| {piece} | {cells} |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(args.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
