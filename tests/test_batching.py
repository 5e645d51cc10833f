"""batching.where_needed against the plain `jnp.where` it stands for, and the loop on both paths."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.interpreters import batching as jax_batching  # vmap's batching of a jaxpr (jax 0.10)

from hvs_jax import batching, loop
from hvs_jax import config as C
from hvs_jax.experiments import servo
from hvs_jax.planner import ik

# m, rad: float32 rounding of the same solves in another fusion (1e-7 on the first tick that
# differs), grown by the closed loop over the 30 ticks (6e-5 rad seen); a rollout handed another's
# plan is off by centimetres, and the plans, switches and counts must agree exactly.
LOOP_SPARSE_VS_DENSE_TOL = 2e-4
# m: a sensor output that moves by more than this between the two paths has flipped a quantum (a
# depth plane, a ray at the silhouette: millimetres); their own rounding moves it by ~1e-6.
SENSOR_QUANTUM_TOL_M = 1e-4


def _fn(x, w):
    """Something with a loop and a pytree output, like the IK: a few Newton steps on x**2 = w."""
    y = jax.lax.fori_loop(0, 5, lambda _, y: 0.5 * (y + w / y), x)
    return {"root": y, "ok": jnp.abs(y * y - w) < 1e-3}


def _reference(needed, x, w, other):
    return jax.tree.map(lambda a, b: jnp.where(needed, a, b), jax.vmap(_fn)(x, w), other)


@pytest.mark.parametrize("batch, chunk", [(7, 3), (12, 4), (5, 32)])
def test_where_needed_is_where_of_fn(batch, chunk):
    rng = np.random.default_rng(batch)
    x = jnp.asarray(rng.uniform(0.5, 2.0, batch), jnp.float32)
    w = jnp.asarray(rng.uniform(1.0, 4.0, batch), jnp.float32)
    other = {"root": jnp.full(batch, -1.0), "ok": jnp.zeros(batch, bool)}
    f = jax.jit(jax.vmap(lambda n, x, w, o: batching.where_needed(n, _fn, (x, w), o, chunk=chunk)))
    masks = [np.zeros(batch, bool), np.ones(batch, bool), rng.random(batch) < 0.4, rng.random(batch) < 0.8]
    for needed in masks:
        got = f(jnp.asarray(needed), x, w, other)
        want = _reference(jnp.asarray(needed), x, w, other)
        np.testing.assert_array_equal(got["ok"], want["ok"])
        np.testing.assert_allclose(got["root"], want["root"], rtol=1e-6, atol=0)
        np.testing.assert_array_equal(np.asarray(got["root"])[~needed], -1.0)  # untouched where not needed


def test_where_needed_unbatched_and_with_unbatched_arguments():
    """Unbatched it is a lax.cond; an argument shared by the batch (w) is broadcast."""
    one = jax.jit(lambda n, x: batching.where_needed(n, _fn, (x, jnp.float32(2.0)), {"root": x, "ok": False}))
    np.testing.assert_allclose(one(True, jnp.float32(1.0))["root"], np.sqrt(2.0), rtol=1e-6)
    assert float(one(False, jnp.float32(1.0))["root"]) == 1.0
    x = jnp.asarray([1.0, 1.5, 0.7], jnp.float32)
    needed = jnp.asarray([True, False, True])
    got = jax.vmap(lambda n, xi: batching.where_needed(n, _fn, (xi, jnp.float32(2.0)), {"root": xi, "ok": False}))(
        needed, x
    )
    np.testing.assert_allclose(got["root"], [np.sqrt(2.0), 1.5, np.sqrt(2.0)], rtol=1e-6)


def test_fn_may_close_over_traced_values():
    """fn closing over a traced value (w: batched under vmap, a jit argument unbatched) is
    where(needed, fn, otherwise) too: the closure is passed to the batched rule as an argument.
    (Before fn was traced once by jax.closure_convert, a batched closure failed in custom_vmap.)"""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.uniform(0.5, 2.0, 5), jnp.float32)
    w = jnp.asarray(rng.uniform(1.0, 4.0, 5), jnp.float32)
    needed = np.array([True, False, True, True, False])
    other = {"root": -x, "ok": jnp.zeros(5, bool)}
    f = jax.jit(jax.vmap(lambda n, xi, wi, o: batching.where_needed(n, lambda a: _fn(a, wi), (xi,), o, chunk=2)))
    got, want = f(jnp.asarray(needed), x, w, other), _reference(jnp.asarray(needed), x, w, other)
    np.testing.assert_array_equal(got["ok"], want["ok"])
    np.testing.assert_allclose(got["root"], want["root"], rtol=1e-6, atol=0)
    one = jax.jit(lambda n, xi, wi: batching.where_needed(n, lambda a: _fn(a, wi), (xi,), {"root": xi, "ok": False}))
    np.testing.assert_allclose(one(True, x[0], w[0])["root"], np.sqrt(w[0]), rtol=1e-6)
    assert float(one(False, x[0], w[0])["root"]) == float(x[0])


def test_where_needed_dense_is_plain_where():
    x = jnp.asarray([1.0, 3.0], jnp.float32)
    other = {"root": jnp.zeros(2), "ok": jnp.zeros(2, bool)}
    f = jax.vmap(lambda n, xi, o: batching.where_needed(n, _fn, (xi, xi), o, dense=True))
    got = f(jnp.asarray([True, False]), x, other)
    want = _reference(jnp.asarray([True, False]), x, x, other)
    np.testing.assert_array_equal(got["root"], want["root"])


def test_batched_like_changes_no_value():
    """Every leaf is itself, bit for bit and dtype for dtype, unbatched and under vmap, whatever
    the scalar ref (a NaN too); a ref that is not a scalar is refused."""
    tree = {
        "f": jnp.float32(-0.0),
        "i": jnp.int32(7),
        "b": jnp.bool_(True),
        "v": jnp.array([1.5, jnp.nan, -jnp.inf], jnp.float32),
    }
    bits = lambda x: (np.asarray(x).dtype, np.asarray(x).shape, np.asarray(x).tobytes())  # noqa: E731
    for ref in (jnp.float32(2.0), jnp.float32(jnp.nan), jnp.int32(0)):
        got = jax.jit(batching.batched_like)(tree, ref)
        assert {k: bits(v) for k, v in got.items()} == {k: bits(v) for k, v in tree.items()}
    refs = jnp.array([1.0, jnp.nan, 3.0], jnp.float32)
    got = jax.vmap(lambda r: batching.batched_like(tree, r))(refs)
    want = jax.tree.map(lambda x: jnp.stack([x] * 3), tree)
    assert {k: bits(v) for k, v in got.items()} == {k: bits(v) for k, v in want.items()}
    with pytest.raises(ValueError, match="scalar"):
        batching.batched_like(tree, jnp.zeros(2))


def _batching_passes(monkeypatch, fn, *args) -> int:
    """The most passes vmap's fixpoint took over one loop body while tracing jax.vmap(fn)(*args):
    the number of distinct batched-input patterns a jaxpr was batched with (1: one pass)."""
    patterns, keep = collections.defaultdict(set), []
    orig = jax_batching._batch_jaxpr_axes

    def counting(closed_jaxpr, axis_data, in_axes, out_axes_dest):
        keep.append(closed_jaxpr)  # held, so that no id is reused
        patterns[id(closed_jaxpr.jaxpr)].add(tuple(a is not jax_batching.not_mapped for a in in_axes))
        return orig(closed_jaxpr, axis_data, in_axes, out_axes_dest)

    with monkeypatch.context() as m:
        m.setattr(jax_batching, "_batch_jaxpr_axes", counting)
        jax.make_jaxpr(jax.vmap(fn))(*args)
    assert patterns, "no loop body was batched: the count looks at the wrong function"
    return max(len(p) for p in patterns.values())


def test_loops_with_a_batched_start_are_batched_in_one_pass(monkeypatch, wc):
    """vmap batches the IK's Levenberg-Marquardt step, and where_needed's loop over gathered
    chunks, in one pass: their carries (the damping and the stall window, the chunk counter:
    constants) start batched (batching.batched_like). The control, a loop whose carry starts as
    a constant and turns batched, takes two passes: the count can fail. (The chunk loop is
    vmapped, over the devices' blocks, only when the device count divides the batch: on one
    device its check holds either way.)"""
    control = lambda x: jax.lax.fori_loop(0, 3, lambda i, c: (c[0] + x, c[1] * x), (x, jnp.float32(1.0)))  # noqa: E731
    assert _batching_passes(monkeypatch, control, jnp.ones(4)) == 2
    q = jnp.tile(jnp.asarray(wc.home_q, jnp.float32), (4, 1))
    y = jnp.tile(jnp.array([0.5, 0.2, 0.8], jnp.float32), (4, 1))
    a = jnp.tile(jnp.array([0.0, 0.0, -1.0], jnp.float32), (4, 1))
    assert _batching_passes(monkeypatch, lambda q, y, a: ik.solve_one(wc, q, y, a).q, q, y, a) == 1
    x = jnp.linspace(0.5, 2.0, 4, dtype=jnp.float32)
    other = {"root": -x, "ok": jnp.zeros(4, bool)}
    gathered = lambda n, x, o: batching.where_needed(n, _fn, (x, x + 1.0), o, chunk=1)  # noqa: E731
    assert _batching_passes(monkeypatch, gathered, jnp.array([True, False, True, True]), x, other) == 1


def _sensor_flip_tick(a: loop.Trace, b: loop.Trace) -> np.ndarray:
    """Per rollout, the first tick at which a sensor's output differs between two traces by more
    than rounding (a detection flag, or a position by over SENSOR_QUANTUM_TOL_M); n_ticks if none."""
    differs = []
    for name in ("etoh_m", "einh_m", "kinect_m"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        differs.append((np.abs(x - y) > SENSOR_QUANTUM_TOL_M).reshape(x.shape[:2] + (-1,)).any(-1))
    for name in ("etoh_ok", "einh_ok", "kinect_ok"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        differs.append((x != y).reshape(x.shape[:2] + (-1,)).any(-1))
    differs = np.any(differs, axis=0)  # (rollouts, ticks)
    return np.where(differs.any(axis=1), differs.argmax(axis=1), differs.shape[1])


def _assert_same(a, b, name):
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "biu":
        np.testing.assert_array_equal(a, b, err_msg=name)
    else:
        np.testing.assert_allclose(a, b, atol=LOOP_SPARSE_VS_DENSE_TOL, rtol=0, err_msg=name)


@pytest.mark.e2e
def test_the_loop_plans_the_same_on_the_gathered_path(monkeypatch):
    """The loop with the plan stage's IK and Cartesian segment computed only for the rollouts that
    plan on a tick, against every rollout computing them (dense): the same plans, switches, paths
    and metrics, to float32 rounding, on a batch whose rollouts plan on different ticks.

    The closed loop carries the two paths' rounding (~1e-6 rad) into the sensors, whose outputs
    are quantised (30 depth planes, rays at the silhouette): a quantum may flip (a ~mm step)
    late in a rollout, and from that tick on the two are different rollouts. Each rollout is
    compared up to that tick, where its arm must still agree to rounding (the flip is the sensor's,
    not a plan handed to the wrong rollout), and its final metrics if none flipped."""
    cfg = C.replace(C.Config(), {"planner.planning": "parallel"})  # stop-and-go plans on a common 1 s beat
    exp = servo.build("ball", cfg, horizon_s=3.0, repeats=1, seed=3)
    sc = jax.tree.map(lambda x: x[:8], exp.scenarios)
    params = loop.cross([loop.default_params(exp.task.wc.config)], sc)[0]

    def run():  # traced anew each call, so the monkeypatch below takes effect
        return jax.jit(jax.vmap(lambda p, s: loop.rollout(exp.task, p, s, trace=True)))(params, sc)

    gathered = run()
    where = batching.where_needed
    monkeypatch.setattr(batching, "where_needed", lambda *a, **k: where(*a, **{**k, "dense": True}))
    dense = run()
    (m_g, tr_g), (m_d, tr_d) = gathered, dense
    flip = _sensor_flip_tick(tr_g, tr_d)
    n_ticks = exp.task.n_ticks
    planned = np.asarray(tr_g.plan_now)
    for i, t in enumerate(flip):  # the plan stage ran inside every compared window
        assert planned[i, 1:t].sum() >= 2, (i, t, "compare at least two plans after the first tick")
    boundary = np.asarray(tr_g.boundary)
    window = np.arange(n_ticks)[None] < flip[:, None]
    assert (boundary & window).any(axis=0).sum() > (boundary | ~window).all(axis=0).sum(), "plans on different ticks"
    trace_leaves = jax.tree_util.tree_leaves_with_path(tr_g)
    for (path, a), b in zip(trace_leaves, jax.tree.leaves(tr_d), strict=True):
        for i, t in enumerate(flip):
            _assert_same(np.asarray(a)[i, :t], np.asarray(b)[i, :t], f"rollout {i}{jax.tree_util.keystr(path)}")
            if t < n_ticks and path[0].name in ("qpos", "tip_m"):  # the arm the sensors saw, at the flip
                _assert_same(np.asarray(a)[i, t], np.asarray(b)[i, t], f"rollout {i}{jax.tree_util.keystr(path)}")
    unflipped = flip == n_ticks
    assert unflipped.sum() >= len(flip) // 2, flip
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(m_g), jax.tree.leaves(m_d), strict=True):
        _assert_same(np.asarray(a)[unflipped], np.asarray(b)[unflipped], jax.tree_util.keystr(path))
