"""Models as pure functions: shapes, robustness, Couplet ignoring the target, conv impls, vmap, BN, dropout.

Compiles dominate the run time here, so every jitted program is built once (``_vg``) and reused.
"""

from dataclasses import replace
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.config import ConfigError, ExecConfig, ModelConfig
from sonnet_jax.models import layers as L
from sonnet_jax.models import sonnet, tcn
from sonnet_jax.models.registry import MODEL_NAMES, describe_models, get_model, model_config, param_count
from sonnet_jax.ops import conv as C
from sonnet_jax.ops.conv import ConvSpec
from sonnet_jax.spec import FeatureSpec

SPEC = FeatureSpec(groups=("body", "gaze", "headpose", "speaking"), fps=2.5)  # T=15, F=33
KEY = jax.random.PRNGKey(7)


def _batch(spec=SPEC, B=4, seed=0, fill=None):
    rng = np.random.default_rng(seed)
    if fill is not None:
        b = {k: np.full((B, spec.frames, spec.width), fill, np.float32) for k in ("target", "left", "right")}
        b["bite"] = np.full((B, 2), fill, np.float32)
        return {k: jnp.asarray(v) for k, v in b.items()}
    b = {k: rng.normal(size=(B, spec.frames, spec.width)).astype(np.float32) for k in ("target", "left", "right")}
    b["bite"] = rng.uniform(0, 3, size=(B, 2)).astype(np.float32)
    return {k: jnp.asarray(v) for k, v in b.items()}


LAX = ConvSpec("lax")


def _cfg(name, **kw):
    return model_config(name, "tiny", **kw)


def _init(cfg, seed=0, spec=SPEC, conv=LAX):
    return get_model(cfg.name).init(jax.random.PRNGKey(seed), cfg, spec, conv=conv)


def _apply(cfg, v, batch, *, spec=SPEC, train=False, rng=None, conv=LAX):
    return get_model(cfg.name).apply(v, batch, cfg=cfg, spec=spec, train=train, rng=rng, conv=conv)


@lru_cache(maxsize=None)
def _vg(cfg, train, vmapped=False, spec=SPEC, conv=LAX):
    """jit(value_and_grad) of (BCE-like loss + L2) -> ((loss, (logits, new_stats)), grads wrt params)."""
    m = get_model(cfg.name)

    def loss(params, stats, batch, rng):
        logits, st = m.apply(
            {"params": params, "batch_stats": stats}, batch, cfg=cfg, spec=spec, train=train, rng=rng, conv=conv
        )
        return jnp.mean(jax.nn.softplus(-logits) + 0.3 * logits) + m.l2_penalty(params, cfg), (logits, st)

    f = jax.value_and_grad(loss, has_aux=True)
    return jax.jit(jax.vmap(f) if vmapped else f)


def _run(cfg, v, batch, train, rng=KEY, conv=LAX):
    return _vg(cfg, train, conv=conv)(v["params"], v["batch_stats"], batch, rng)


def _leaves(t):
    return jax.tree_util.tree_leaves(t)


# ---------------------------------------------------------------------------------------------- conv


CONV_CASES = [  # (x shape, kernel shape, stride, padding, dilation)
    ((2, 9, 11, 3), (3, 3, 3, 5), 1, "same", 1),
    ((2, 10, 11, 3), (3, 3, 3, 5), 2, "valid", 1),  # even/odd sizes, strided valid
    ((2, 9, 11, 4), (1, 1, 4, 2), 2, "valid", 1),  # 1x1 stride 2
    ((2, 8, 6, 1), (3, 3, 1, 4), 2, "same", 1),  # 1 input channel, strided same
    ((2, 12, 1, 3), (3, 1, 3, 4), 1, "valid", (2, 1)),  # the TCN's dilated conv
]


ONEDNN = pytest.param("onednn", marks=pytest.mark.skipif(not C.native.available(), reason="oneDNN conv unavailable"))


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["im2col", ONEDNN])
def test_conv_impls_equal_lax_forward_and_grad(impl):
    for n, (xs, ks, st, pad, dil) in enumerate(CONV_CASES):
        x = jax.random.normal(jax.random.PRNGKey(3 * n), xs)
        k = jax.random.normal(jax.random.PRNGKey(3 * n + 1), ks)
        b = jax.random.normal(jax.random.PRNGKey(3 * n + 2), ks[-1:])

        def both(x, k, b):  # one compile per case: the impl and the lax oracle, forward and gradient
            out = []
            for im in (impl, "lax"):

                def f(x, k, b, im=im):
                    return C.conv2d(x, k, b, stride=st, padding=pad, dilation=dil, impl=im)

                out.append((f(x, k, b),) + jax.grad(lambda *a: jnp.sum(jnp.sin(f(*a))), argnums=(0, 1, 2))(x, k, b))
            return out

        got, ref = jax.jit(both)(x, k, b)
        for what, a, r in zip(("y", "dx", "dk", "db"), got, ref):
            assert a.shape == r.shape
            np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-4, err_msg=f"{impl} {what} {xs} {ks} {st} {pad}")


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["im2col", ONEDNN])
def test_conv_impls_under_vmap_of_grad(impl):
    """Per-fold weights: vmap(grad) and grad(vmap) both equal a per-fold loop of lax grads."""
    xs = jax.random.normal(jax.random.PRNGKey(0), (3, 2, 7, 9, 3))
    ks = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 3, 3, 4))

    def loss(x, k, impl):
        return jnp.sum(jnp.sin(C.conv2d(x, k, stride=1, padding="same", impl=impl)))

    @jax.jit
    def all_ways(xs, ks):
        loop = [jax.grad(loss, argnums=(0, 1))(xs[i], ks[i], "lax") for i in range(3)]
        vg = jax.vmap(jax.grad(lambda x, k: loss(x, k, impl), argnums=(0, 1)))(xs, ks)
        gv = jax.grad(lambda x, k: jnp.sum(jax.vmap(lambda a, b: loss(a, b, impl))(x, k)), argnums=(0, 1))(xs, ks)
        shared = jax.vmap(lambda x: C.conv2d(x, ks[0], impl=impl))(xs)  # folds merged into the conv batch
        return loop, vg, gv, shared, jax.vmap(lambda x: C.conv2d(x, ks[0], impl="lax"))(xs)

    loop, vg, gv, shared, shared_ref = all_ways(xs, ks)
    for i in range(3):
        for j in range(2):
            np.testing.assert_allclose(vg[j][i], loop[i][j], rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(gv[j][i], loop[i][j], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(shared, shared_ref, rtol=1e-5, atol=1e-5)


def test_conv_errors():
    x = jnp.zeros((1, 2, 5, 1))
    with pytest.raises(ValueError, match="too small"):
        C.conv2d(x, jnp.zeros((3, 3, 1, 2)), stride=2, padding="valid", impl="lax")
    with pytest.raises(ValueError, match="channel"):
        C.conv2d(x, jnp.zeros((3, 3, 2, 2)), impl="lax")
    with pytest.raises(ValueError, match="impl"):
        C.conv2d(x, jnp.zeros((1, 1, 1, 2)), impl="fft")
    # formulations that are no longer the package's are refused by name, listing the valid ones
    for gone in ("lax_loop", "lax_dw", "winograd"):
        with pytest.raises(ValueError, match=rf"unknown conv impl '{gone}'; choose one of \['auto', 'lax', 'im2col', "):
            C.conv2d(x, jnp.zeros((1, 1, 1, 2)), impl=gone)
        with pytest.raises(
            ConfigError, match=rf"exec.conv_impl must be one of \['auto', 'lax', 'im2col', .*got '{gone}'"
        ):
            ExecConfig(conv_impl=gone)
    assert C.resolve_impl("auto") in C.IMPLS


def test_maxpool_matches_its_definition():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7, 3))
    y = L.maxpool2d(x, 2)
    assert y.shape == (2, 2, 3, 3)
    np.testing.assert_allclose(y[1, 1, 2, 0], jnp.max(x[1, 2:4, 4:6, 0]))
    np.testing.assert_array_equal(L.maxpool2d(x, 1), x)


def _maxpool_oracle(x, p):
    """numpy: per window, the first maximal element (row-major; the first NaN where there is one) and
    the gradient of sum(g * pool(x)) that goes to it alone."""
    b, h, w, c = x.shape
    ho, wo = h // p, w // p
    y, grad_to = np.zeros((b, ho, wo, c), x.dtype), np.zeros(x.shape, bool)
    for n, i, j, ch in np.ndindex(b, ho, wo, c):
        win = x[n, i * p : (i + 1) * p, j * p : (j + 1) * p, ch].ravel()
        k = int(np.argmax(win))  # numpy's argmax: the first maximum, the first NaN if any
        y[n, i, j, ch] = win[k]
        grad_to[n, i * p + k // p, j * p + k % p, ch] = True
    return y, grad_to


@pytest.mark.parametrize("channels", [3, L.PHASE_POOL_CHANNELS])  # both formulations of the pool
@pytest.mark.parametrize("pool", [2, 3])
def test_maxpool_gradient_goes_to_the_first_maximal_element(pool, channels):
    """Ties (the zeros after a ReLU), NaN and a cropped edge: forward and gradient against numpy, jitted
    and eager, and under vmap (the folds)."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, 7, 8, channels)).astype(np.float32)
    x[0, :3, :3, 0] = 0.0  # a window of ties
    x[1, 1, 1, 1] = np.nan
    x[1, 0, 1, 2] = x[1, 1, 0, 2] = 5.0  # a tie for the maximum
    g = rng.normal(size=(2, 7 // pool, 8 // pool, channels)).astype(np.float32)
    want_y, to = _maxpool_oracle(x, pool)
    want_dx = np.zeros_like(x)
    for n, i, j, ch in zip(*np.nonzero(to)):
        want_dx[n, i, j, ch] = g[n, i // pool, j // pool, ch]

    def grad(x):  # the cotangent g straight through the pool (NaN included)
        return jax.vjp(lambda a: L.maxpool2d(a, pool), x)[1](jnp.asarray(g))[0]

    for run in (grad, jax.jit(grad)):
        np.testing.assert_array_equal(np.asarray(run(jnp.asarray(x))), want_dx)
    np.testing.assert_array_equal(np.asarray(jax.jit(L.maxpool2d, static_argnums=1)(x, pool)), want_y)
    folds = jnp.stack([jnp.asarray(x), jnp.asarray(-x)])
    got = jax.vmap(lambda a: L.maxpool2d(a, pool))(folds)
    np.testing.assert_array_equal(np.asarray(got[1]), _maxpool_oracle(-x, pool)[0])


def test_channel_broadcast_and_its_gradient_the_channel_sum():
    """The block inputs' 1-channel broadcast: forward as jnp.broadcast_to, gradient as the gradient of
    jnp.broadcast_to (the sum over the channels), jitted and under vmap (the folds)."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(2, 3, 5, 1)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(2, 3, 5, 32)).astype(np.float32))
    y = L.channel_broadcast(x, 32)
    np.testing.assert_array_equal(np.asarray(y), np.broadcast_to(np.asarray(x), (2, 3, 5, 32)))

    def vjp(f):
        return lambda a, ct: jax.vjp(f, a)[1](ct)[0]

    want = vjp(lambda a: jnp.broadcast_to(a, (2, 3, 5, 32)))(x, g)
    for run in (vjp(lambda a: L.channel_broadcast(a, 32)), jax.jit(vjp(lambda a: L.channel_broadcast(a, 32)))):
        got = run(x, g)
        assert got.shape == x.shape
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    folds = jax.vmap(vjp(lambda a: L.channel_broadcast(a, 32)))(jnp.stack([x, 2 * x]), jnp.stack([g, -g]))
    np.testing.assert_allclose(np.asarray(folds[1]), -np.asarray(want), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_batchnorm_is_keras_batchnormalization():
    """The models' BN (flax BatchNorm as the SoNNET builds it): train mode normalises with the batch's
    biased moments and moves the running averages by 1 - momentum; eval uses them, epsilon 1e-3."""
    cfg = _cfg("couplet-sonnet", bn_momentum=0.99)
    v = _init(cfg)
    batch = _batch(B=5, seed=11)
    _, st = _apply(cfg, v, batch, train=True, rng=KEY)
    x = np.asarray(batch["right"])  # bn_x2 normalises the raw right window (one channel)
    np.testing.assert_allclose(st["bn_x2"]["mean"], [0.01 * x.mean()], rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(st["bn_x2"]["var"], [0.99 + 0.01 * x.var()], rtol=1e-4)
    import flax.linen as nn

    bn = nn.BatchNorm(use_running_average=False, momentum=0.99, epsilon=1e-3, use_fast_variance=False)
    xs = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7, 3)) * 3 + 1
    out, new = bn.apply(
        {
            "params": {"scale": jnp.ones(3), "bias": jnp.zeros(3)},
            "batch_stats": {"mean": jnp.zeros(3), "var": jnp.ones(3)},
        },
        xs,
        mutable=["batch_stats"],
    )
    mean, var = xs.mean((0, 1, 2)), xs.var((0, 1, 2))
    np.testing.assert_allclose(out, (xs - mean) / np.sqrt(var + 1e-3), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(new["batch_stats"]["var"], 0.99 + 0.01 * var, rtol=1e-5)


# ---------------------------------------------------------------------------------------------- models


@pytest.mark.slow
@pytest.mark.parametrize("name", ["triplet-sonnet", "triplet-tcn"])  # the couplets are subsets of these
def test_shapes_and_no_nan_on_degenerate_inputs(name):
    cfg = _cfg(name)
    v = _init(cfg)
    stats_struct = jax.tree_util.tree_structure(v["batch_stats"])
    for fill in (None, 0.0, 3.0):
        for train in (True, False):
            (val, (logits, st)), g = _run(cfg, v, _batch(fill=fill), train)
            assert logits.shape == (4,) and logits.dtype == jnp.float32
            assert jax.tree_util.tree_structure(st) == stats_struct
            assert all(bool(jnp.all(jnp.isfinite(a))) for a in [val, logits] + _leaves((g, st))), (fill, train)
            if fill is None:  # gradients on real data are not all zero
                assert sum(float(jnp.sum(jnp.abs(a))) for a in _leaves(g)) > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", MODEL_NAMES)
def test_couplet_ignores_target_frames(name):
    cfg = _cfg(name)
    v = _init(cfg)
    batch = _batch()
    other = dict(batch, target=batch["target"] * 7.0 + 3.0)
    a = _run(cfg, v, batch, True)  # training mode: dropout, batch statistics and gradients all involved
    b = _run(cfg, v, other, True)
    if name.startswith("couplet"):  # logits, new stats and gradients all identical
        for x, y in zip(_leaves(a), _leaves(b)):
            np.testing.assert_array_equal(x, y)
    else:  # the triplet models do look at the target
        assert not np.allclose(a[0][1][0], b[0][1][0])
    # the bite features reach every model's output
    c = _run(cfg, v, dict(batch, bite=batch["bite"] + 1.0), True)
    assert not np.allclose(c[0][1][0], a[0][1][0])
    assert get_model(name).uses_target_frames == name.startswith("triplet")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["triplet-sonnet", "couplet-sonnet"])
@pytest.mark.parametrize("impl", ["lax", "im2col", "auto"])
def test_jit_gradient_equals_the_eager_gradient(name, impl):
    """jit(grad) of the training loss == the op-by-op gradient (train mode, so BN uses batch moments).
    Guards the max-pool's gradient: a ``x == max(x)`` mask broke under XLA CPU's fusion (the two
    sides rounded differently), which took 10-30 % off the SoNNET's jitted gradient with im2col."""
    cfg = _cfg(name, dropout=0.0)
    v, batch, conv = _init(cfg, seed=1), _batch(B=8, seed=2), ConvSpec(impl)
    m = get_model(name)

    def loss(params):
        logits, _ = m.apply(
            {"params": params, "batch_stats": v["batch_stats"]}, batch, cfg=cfg, spec=SPEC, train=True, conv=conv
        )
        return jnp.mean(jax.nn.softplus(-logits) + 0.3 * logits)

    eager = np.concatenate([np.ravel(g) for g in _leaves(jax.grad(loss)(v["params"]))])
    jitted = np.concatenate([np.ravel(g) for g in _leaves(jax.jit(jax.grad(loss))(v["params"]))])
    assert np.linalg.norm(jitted - eager) <= 1e-4 * np.linalg.norm(eager)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["triplet-sonnet", "triplet-tcn"])
def test_vmap_over_folds_equals_loop(name):
    """The trainer's pattern jit(vmap(value_and_grad)) over 3 folds (conv impl "auto") == a per-fold loop of
    the same formulations; the logits also == lax. (Each formulation's gradient equals lax's conv by
    conv in test_conv_impls_*, and jit's model gradient equals the eager one in
    test_jit_gradient_equals_the_eager_gradient.)"""
    cfg = _cfg(name)
    auto = ConvSpec("auto")
    n = 3
    vs = [_init(cfg, seed=10 + i) for i in range(n)]
    bs = [_batch(seed=20 + i) for i in range(n)]
    rngs = jax.random.split(jax.random.PRNGKey(3), n)
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)  # noqa: E731
    sv = stack(vs)
    (_, (lo_v, st_v)), g_v = _vg(cfg, True, vmapped=True, conv=auto)(sv["params"], sv["batch_stats"], stack(bs), rngs)
    for i in range(n):
        (_, (lo_i, st_i)), g_i = _run(cfg, vs[i], bs[i], True, rngs[i], conv=auto)
        (_, (lo_lax, _)), _ = _run(cfg, vs[i], bs[i], True, rngs[i])
        # logits are O(1); a batched matmul (im2col without oneDNN) sums in another order than the
        # per-fold one, which three training-mode BNs amplify to ~2e-5
        np.testing.assert_allclose(lo_v[i], lo_i, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(lo_v[i], lo_lax, rtol=1e-4, atol=1e-4)
        for a, b in zip(_leaves((st_v, g_v)), _leaves((st_i, g_i))):
            np.testing.assert_allclose(a[i], b, rtol=2e-3, atol=2e-5)
    assert not np.allclose(lo_v[0], lo_v[1])  # folds really differ


@pytest.mark.slow
@pytest.mark.parametrize("name", ["triplet-sonnet", "triplet-tcn"])
def test_dropout_only_in_training(name):
    cfg = _cfg(name)
    v = _init(cfg)
    batch = _batch()
    logits = lambda train, rng: _run(cfg, v, batch, train, rng)[0][1][0]  # noqa: E731
    np.testing.assert_array_equal(logits(False, jax.random.PRNGKey(1)), logits(False, jax.random.PRNGKey(2)))
    assert not np.allclose(logits(True, jax.random.PRNGKey(1)), logits(True, jax.random.PRNGKey(2)))
    # eval mode needs no rng at all; train mode does
    e, _ = _apply(cfg, v, batch, train=False)
    np.testing.assert_allclose(e, logits(False, jax.random.PRNGKey(1)), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="rng"):
        _apply(cfg, v, batch, train=True)


@pytest.mark.slow
def test_bn_running_stats_update_in_train_mode_only():
    cfg = _cfg("triplet-sonnet")
    v = _init(cfg)
    batch = _batch()
    st_eval = _run(cfg, v, batch, False)[0][1][1]
    for a, b in zip(_leaves(st_eval), _leaves(v["batch_stats"])):
        np.testing.assert_array_equal(a, b)
    st = _run(cfg, v, batch, True)[0][1][1]
    x = np.asarray(batch["left"])
    np.testing.assert_allclose(st["bn_x1"]["mean"], [0.01 * x.mean()], rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(st["bn_x1"]["var"], [0.99 + 0.01 * x.var()], rtol=1e-4)
    unchanged = [k for k in st if np.allclose(st[k]["mean"], v["batch_stats"][k]["mean"])]
    assert not unchanged


@pytest.mark.slow
def test_small_input_rules_and_too_small_spec():
    for drop, (k, pool) in [
        ((), (3, 2)),
        (("body_face",), (3, 1)),
        (("body_face", "speaking"), (1, 1)),
        (("body_face", "gaze"), (1, 1)),
    ]:
        spec = FeatureSpec.from_drop(drop, fps=2.5)
        assert sonnet.small_input_rules(spec.width) == (k, pool)
        cfg = _cfg("triplet-sonnet")
        v = jax.eval_shape(lambda: _init(cfg, spec=spec))
        assert v["params"]["conv_a2"]["kernel"].shape[:2] == (k, k)
    for drop in [("body_face",), ("body_face", "gaze")]:  # F = 5 (no pooling) and F = 1 (1x1 kernels)
        spec = FeatureSpec.from_drop(drop, fps=2.5)
        out, _ = _apply(cfg, _init(cfg, spec=spec), _batch(spec), spec=spec)
        assert out.shape == (4,) and bool(jnp.all(jnp.isfinite(out)))
    with pytest.raises(ValueError, match="too small"):
        _init(cfg, spec=FeatureSpec(fps=2.0))  # T = 12 frames: branch 1 collapses to nothing
    with pytest.raises(ValueError, match="expects diner windows"):
        _apply(cfg, _init(cfg), _batch(FeatureSpec(fps=2.5)))


@pytest.mark.slow
def test_l2_penalty_covers_sonnet_convs_and_with_l2_dense_the_hidden_dense_layers():
    cfg = _cfg("triplet-sonnet", l2=0.5)
    p = _init(cfg)["params"]

    def sq(keys):
        return sum(float(jnp.sum(p[k]["kernel"] ** 2) + jnp.sum(p[k]["bias"] ** 2)) for k in keys)

    want = 0.5 * sq([k for k in p if "conv" in k])
    np.testing.assert_allclose(float(get_model(cfg.name).l2_penalty(p, cfg)), want, rtol=1e-5)
    assert want > 0
    dense = replace(cfg, l2_dense=True)  # the reference code: both hidden Dense layers too, not bn_head/out
    np.testing.assert_allclose(
        float(get_model(cfg.name).l2_penalty(p, dense)), want + 0.5 * sq(["dense1", "dense2"]), rtol=1e-5
    )
    cfg_t = _cfg("triplet-tcn", l2=0.5)
    assert float(get_model(cfg_t.name).l2_penalty(_init(cfg_t)["params"], cfg_t)) == 0.0


def test_param_counts_and_describe_models():
    spec = FeatureSpec()
    text = describe_models("paper")
    for name in MODEL_NAMES:
        cfg = model_config(name, "paper")
        v = jax.eval_shape(lambda: get_model(name).init(jax.random.PRNGKey(0), cfg, spec))
        assert f"| {name} |" in text and f"{param_count(v):,}" in text
        if "tcn" in name:  # independent count of keras-tcn's block + Dense
            cin, nf, k = spec.width * (3 if name.startswith("triplet") else 2), 50, 7
            want = 0
            for _ in cfg.tcn_dilations:
                want += k * cin * nf + nf + k * nf * nf + nf + (cin * nf + nf if cin != nf else 0)
                cin = nf
            assert param_count(v) == want + nf + 200 + 1
    assert model_config("triplet-sonnet", "paper").w == 2.0
    with pytest.raises(ConfigError):
        model_config("triplet-sonnet", "huge")
    with pytest.raises(ConfigError):
        ModelConfig(name="lstm")


def test_tcn_is_causal_and_uses_last_step():
    cfg = _cfg("triplet-tcn")
    v = _init(cfg)
    batch = _batch()
    base = _run(cfg, v, batch, False)[0][1][0]
    # receptive field 1 + 2*(3-1)*(1+2) = 13 < T = 15: frames 0 and 1 cannot reach the last step
    assert tcn.receptive_field(cfg) == 13
    early = dict(batch, left=batch["left"].at[:, :2].add(10.0))
    np.testing.assert_allclose(_run(cfg, v, early, False)[0][1][0], base, rtol=1e-6, atol=1e-6)
    late = dict(batch, left=batch["left"].at[:, -1].add(10.0))
    assert not np.allclose(_run(cfg, v, late, False)[0][1][0], base)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_bite_scale_multiplies_the_bite_features(name):
    """bite_scale (s0, s1) on bite b gives what the unscaled model gives on b * s; and it matters."""
    scale = (0.1, 0.5)
    c1, cs = _cfg(name), _cfg(name, bite_scale=scale)
    v, batch = _init(c1), _batch()
    out = lambda cfg, b: _apply(cfg, v, b)[0]  # noqa: E731
    pre = dict(batch, bite=batch["bite"] * jnp.asarray(scale))
    np.testing.assert_allclose(out(cs, batch), out(c1, pre), rtol=1e-5, atol=1e-6)
    assert not np.allclose(out(cs, batch), out(c1, batch), atol=1e-4)
    with pytest.raises(ConfigError, match="bite_scale"):
        _cfg(name, bite_scale=(0.0, 1.0))


@pytest.mark.slow
@pytest.mark.parametrize("momentum", [0.99, 0.5])
def test_bn_momentum_sets_the_running_average(momentum):
    """After one train-mode call every BN's running mean is m * old + (1 - m) * batch mean."""
    cfg = _cfg("couplet-sonnet", bn_momentum=momentum)
    v, batch = _init(cfg), _batch(B=6, seed=3)
    _, st = _apply(cfg, v, batch, train=True, rng=KEY)
    # bn_x1 normalises the raw left window: its batch mean is the window's mean
    want = momentum * np.asarray(v["batch_stats"]["bn_x1"]["mean"]) + (1 - momentum) * float(np.mean(batch["left"]))
    np.testing.assert_allclose(st["bn_x1"]["mean"], want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("with_onednn", [False, True])
def test_auto_impl_per_backend_and_width(monkeypatch, with_onednn):
    wide, narrow, tcn = (3, 3, 64, 64), (3, 3, 4, 4), (7, 1, 50, 50)
    tcn_narrow, tcn_match = (7, 1, 99, 16), (1, 1, 99, 16)  # the quick preset's TCN
    monkeypatch.setattr(C.native, "available", lambda: with_onednn)
    if jax.default_backend() == "cpu" and with_onednn:
        assert {C.resolve_impl("auto", s, st) for s in (wide, narrow, tcn) for st in (1, 2)} == {"onednn"}
        assert C.resolve_impl("auto", tcn_narrow) == "im2col"
        assert C.resolve_impl("auto", tcn_match) == C.resolve_impl("auto", (1, 1, 2, 1), 2) == "onednn"
    elif jax.default_backend() == "cpu":  # the one pure-XLA CPU formulation, for every shape and stride
        assert {C.resolve_impl("auto", s, st) for s in (wide, narrow, tcn, tcn_narrow) for st in (1, 2)} == {"im2col"}
    else:
        assert {C.resolve_impl("auto", s) for s in (wide, narrow, tcn)} == {"lax"}
    assert C.resolve_impl("im2col", wide) == "im2col"
