"""Models as pure functions: shapes, robustness, Couplet ignoring the target, conv impls, vmap, BN, dropout."""
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.models import conv as C
from sonnet_jax.models import sonnet, tcn
from sonnet_jax.models.registry import (MODEL_NAMES, ModelConfig, describe_models, get_model, l2_penalty,
                                        model_preset, param_count)
from sonnet_jax.spec import FeatureSpec

SPEC = FeatureSpec(groups=("body", "gaze", "headpose", "speaking"), fps=2.5)  # T=15, F=33


def _batch(spec=SPEC, B=4, seed=0, fill=None):
    rng = np.random.default_rng(seed)
    if fill is not None:
        b = {k: np.full((B, spec.frames, spec.width), fill, np.float32) for k in ("target", "left", "right")}
        b["bite"] = np.full((B, 2), fill, np.float32)
        return {k: jnp.asarray(v) for k, v in b.items()}
    b = {k: rng.normal(size=(B, spec.frames, spec.width)).astype(np.float32) for k in ("target", "left", "right")}
    b["bite"] = rng.uniform(0, 3, size=(B, 2)).astype(np.float32)
    return {k: jnp.asarray(v) for k, v in b.items()}


def _setup(name, spec=SPEC, **kw):
    kw.setdefault("conv_impl", "lax")  # eager-friendly; the other impls are compared in the vmap test
    cfg = model_preset(name, "tiny", **kw)
    m = get_model(name)
    return cfg, m, m.init(jax.random.PRNGKey(0), cfg, spec)


# ---------------------------------------------------------------------------------------------- conv


CONV_CASES = [  # (x shape, kernel shape, stride, padding, dilation)
    ((2, 9, 11, 3), (3, 3, 3, 5), 1, "same", 1),
    ((2, 9, 11, 3), (3, 3, 3, 5), 2, "valid", 1),
    ((2, 10, 12, 3), (3, 3, 3, 5), 2, "valid", 1),
    ((2, 9, 11, 4), (1, 1, 4, 2), 2, "valid", 1),
    ((2, 8, 7, 1), (3, 3, 1, 4), 1, "same", 1),
    ((2, 8, 6, 3), (3, 3, 3, 2), 2, "same", 1),
    ((2, 12, 1, 3), (3, 1, 3, 4), 1, "valid", (2, 1)),
]


@pytest.mark.parametrize("impl", ["lax_loop", "im2col", "shift"])
def test_conv_impls_equal_lax_forward_and_grad(impl):
    for n, (xs, ks, st, pad, dil) in enumerate(CONV_CASES):
        x = jax.random.normal(jax.random.PRNGKey(3 * n), xs)
        k = jax.random.normal(jax.random.PRNGKey(3 * n + 1), ks)
        b = jax.random.normal(jax.random.PRNGKey(3 * n + 2), ks[-1:])
        res = {}
        for im in ("lax", impl):
            def f(x, k, b, im=im):
                return C.conv2d(x, k, b, stride=st, padding=pad, dilation=dil, impl=im)
            res[im] = (f(x, k, b),) + jax.grad(lambda *a: jnp.sum(jnp.sin(f(*a))), argnums=(0, 1, 2))(x, k, b)
        for what, a, r in zip(("y", "dx", "dk", "db"), res[impl], res["lax"]):
            assert a.shape == r.shape
            np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-4, err_msg=f"{impl} {what} {xs} {ks} {st} {pad}")


@pytest.mark.parametrize("impl", ["lax_loop", "im2col"])
def test_conv_impls_under_vmap_of_grad(impl):
    """Per-fold weights: vmap(grad) and grad(vmap) both equal a per-fold loop of lax grads."""
    xs = jax.random.normal(jax.random.PRNGKey(0), (3, 2, 7, 9, 3))
    ks = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 3, 3, 4))

    def loss(x, k, impl):
        return jnp.sum(jnp.sin(C.conv2d(x, k, stride=1, padding="same", impl=impl)))

    loop = [jax.grad(loss, argnums=(0, 1))(xs[i], ks[i], "lax") for i in range(3)]
    vg = jax.vmap(jax.grad(lambda x, k: loss(x, k, impl), argnums=(0, 1)))(xs, ks)
    gv = jax.grad(lambda x, k: jnp.sum(jax.vmap(lambda a, b: loss(a, b, impl))(x, k)), argnums=(0, 1))(xs, ks)
    for i in range(3):
        for j in range(2):
            np.testing.assert_allclose(vg[j][i], loop[i][j], rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(gv[j][i], loop[i][j], rtol=1e-4, atol=1e-4)
    # shared weights, batched data only (folds merged into the conv batch)
    y = jax.vmap(lambda x: C.conv2d(x, ks[0], impl=impl))(xs)
    np.testing.assert_allclose(y, jax.vmap(lambda x: C.conv2d(x, ks[0], impl="lax"))(xs), rtol=1e-5, atol=1e-5)


def test_conv_errors():
    x = jnp.zeros((1, 2, 5, 1))
    with pytest.raises(ValueError, match="too small"):
        C.conv2d(x, jnp.zeros((3, 3, 1, 2)), stride=2, padding="valid", impl="lax")
    with pytest.raises(ValueError, match="channel"):
        C.conv2d(x, jnp.zeros((3, 3, 2, 2)), impl="lax")
    with pytest.raises(ValueError, match="impl"):
        C.conv2d(x, jnp.zeros((1, 1, 1, 2)), impl="fft")
    assert C.resolve_impl("auto") in C.IMPLS


def test_maxpool_and_batchnorm_match_definitions():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7, 3))
    y = C.maxpool2d(x, 2)
    assert y.shape == (2, 2, 3, 3)
    np.testing.assert_allclose(y[1, 1, 2, 0], jnp.max(x[1, 2:4, 4:6, 0]))
    p, s = C.bn_init(3)
    out, new = C.batchnorm(p, s, x, train=True)
    np.testing.assert_allclose(out.mean((0, 1, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(new["mean"], 0.01 * x.mean((0, 1, 2)), rtol=1e-5)
    np.testing.assert_allclose(new["var"], 0.99 + 0.01 * x.var((0, 1, 2)), rtol=1e-5)
    out_e, same = C.batchnorm(p, s, x, train=False)
    np.testing.assert_allclose(out_e, x / np.sqrt(1 + 1e-3), rtol=1e-5)
    assert same is s


# ---------------------------------------------------------------------------------------------- models


@pytest.mark.parametrize("name", ["triplet-sonnet", "triplet-tcn"])  # the couplets are subsets of these
def test_shapes_and_no_nan_on_degenerate_inputs(name):
    cfg, m, v = _setup(name)
    stats_struct = jax.tree_util.tree_structure(v["batch_stats"])

    def loss(params, batch, train):
        logits, st = m.apply({"params": params, "batch_stats": v["batch_stats"]}, batch, cfg=cfg, spec=SPEC,
                             train=train, rng=jax.random.PRNGKey(1))
        return jnp.mean(jax.nn.softplus(-logits)) + l2_penalty(params, cfg), (logits, st)

    vg = jax.value_and_grad(loss, has_aux=True)
    for fill in (None, 0.0, 3.0):
        batch = _batch(fill=fill)
        for train in (True, False):
            (val, (logits, st)), g = vg(v["params"], batch, train)
            assert logits.shape == (4,) and logits.dtype == jnp.float32
            assert jax.tree_util.tree_structure(st) == stats_struct
            leaves = [val, logits] + jax.tree_util.tree_leaves((g, st))
            assert all(bool(jnp.all(jnp.isfinite(a))) for a in leaves), (name, fill, train)
            if fill is None:  # gradients on real data are not all zero
                assert sum(float(jnp.sum(jnp.abs(a))) for a in jax.tree_util.tree_leaves(g)) > 0


@pytest.mark.parametrize("name", ["couplet-sonnet", "couplet-tcn", "triplet-sonnet", "triplet-tcn"])
def test_couplet_ignores_target_frames(name):
    cfg, m, v = _setup(name)
    batch = _batch()
    other = dict(batch, target=batch["target"] * 7.0 + 3.0)
    for train in (True, False):
        a, sa = m.apply(v, batch, cfg=cfg, spec=SPEC, train=train, rng=jax.random.PRNGKey(5))
        b, sb = m.apply(v, other, cfg=cfg, spec=SPEC, train=train, rng=jax.random.PRNGKey(5))
        if name.startswith("couplet"):
            np.testing.assert_array_equal(a, b)
            for x, y in zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb)):
                np.testing.assert_array_equal(x, y)
        else:  # the triplet models do look at the target
            assert not np.allclose(a, b)
    # the bite features do reach every model's output
    c, _ = m.apply(v, dict(batch, bite=batch["bite"] + 1.0), cfg=cfg, spec=SPEC, train=False)
    assert not np.allclose(c, m.apply(v, batch, cfg=cfg, spec=SPEC, train=False)[0])
    assert m.uses_target_frames == name.startswith("triplet")


@pytest.mark.parametrize("name,impl", [("triplet-sonnet", "auto"), ("triplet-sonnet", "im2col"),
                                       ("triplet-tcn", "auto")])
def test_vmap_over_folds_equals_loop(name, impl):
    """The trainer's pattern vmap(value_and_grad(loss)) over folds == per-fold loop with lax convs.

    (Run eagerly: jit would trace the same program and costs a long compile here.)"""
    cfg, m, _ = _setup(name, conv_impl=impl)
    cfg_lax = replace(cfg, conv_impl="lax")
    n = 3
    vs = [m.init(jax.random.PRNGKey(10 + i), cfg, SPEC) for i in range(n)]
    bs = [_batch(seed=20 + i) for i in range(n)]
    rngs = jax.random.split(jax.random.PRNGKey(3), n)
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)  # noqa: E731

    def loss(params, stats, b, r, c):
        logits, st = m.apply({"params": params, "batch_stats": stats}, b, cfg=c, spec=SPEC, train=True, rng=r)
        return jnp.mean(jax.nn.softplus(-logits) + 0.3 * logits), (logits, st)

    vg = jax.value_and_grad(loss, has_aux=True)
    sv = stack(vs)
    (_, (lo_v, st_v)), g_v = jax.vmap(lambda p, s, b, r: vg(p, s, b, r, cfg))(
        sv["params"], sv["batch_stats"], stack(bs), rngs)
    for i in range(n):
        (_, (lo_i, st_i)), g_i = vg(vs[i]["params"], vs[i]["batch_stats"], bs[i], rngs[i], cfg_lax)
        np.testing.assert_allclose(lo_v[i], lo_i, rtol=1e-4, atol=1e-5)
        for tree_v, tree_i in ((st_v, st_i), (g_v, g_i)):
            for a, b in zip(jax.tree_util.tree_leaves(tree_v), jax.tree_util.tree_leaves(tree_i)):
                np.testing.assert_allclose(a[i], b, rtol=2e-3, atol=2e-5)
    assert not np.allclose(lo_v[0], lo_v[1])  # folds really differ


@pytest.mark.parametrize("name", ["triplet-sonnet", "triplet-tcn"])
def test_dropout_only_in_training(name):
    cfg, m, v = _setup(name, dropout=0.5)
    batch = _batch()
    e1, _ = m.apply(v, batch, cfg=cfg, spec=SPEC, train=False, rng=jax.random.PRNGKey(1))
    e2, _ = m.apply(v, batch, cfg=cfg, spec=SPEC, train=False, rng=jax.random.PRNGKey(2))
    e3, _ = m.apply(v, batch, cfg=cfg, spec=SPEC, train=False)
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(e1, e3)
    t1, _ = m.apply(v, batch, cfg=cfg, spec=SPEC, train=True, rng=jax.random.PRNGKey(1))
    t2, _ = m.apply(v, batch, cfg=cfg, spec=SPEC, train=True, rng=jax.random.PRNGKey(2))
    assert not np.allclose(t1, t2)
    with pytest.raises(ValueError, match="rng"):
        m.apply(v, batch, cfg=cfg, spec=SPEC, train=True)


def test_bn_running_stats_update_in_train_mode_only():
    cfg, m, v = _setup("triplet-sonnet")
    batch = _batch()
    _, st_eval = m.apply(v, batch, cfg=cfg, spec=SPEC, train=False)
    for a, b in zip(jax.tree_util.tree_leaves(st_eval), jax.tree_util.tree_leaves(v["batch_stats"])):
        np.testing.assert_array_equal(a, b)
    _, st = m.apply(v, batch, cfg=cfg, spec=SPEC, train=True, rng=jax.random.PRNGKey(0))
    x = np.asarray(batch["left"])
    np.testing.assert_allclose(st["bn_x1"]["mean"], [0.01 * x.mean()], rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(st["bn_x1"]["var"], [0.99 + 0.01 * x.var()], rtol=1e-4)
    changed = [not np.allclose(st[k]["mean"], v["batch_stats"][k]["mean"]) for k in st]
    assert all(changed), [k for k, c in zip(st, changed) if not c]


def test_small_input_rules_and_too_small_spec():
    for drop, (k, pool) in [((), (3, 2)), (("body_face",), (3, 1)), (("body_face", "speaking"), (1, 1)),
                            (("body_face", "gaze"), (1, 1))]:
        spec = FeatureSpec.from_drop(drop, fps=2.5)
        assert sonnet.small_input_rules(spec.width) == (k, pool)
        cfg, m, v = _setup("triplet-sonnet", spec=spec)
        assert v["params"]["conv_a2"]["kernel"].shape[:2] == (k, k)
        out, _ = m.apply(v, _batch(spec), cfg=cfg, spec=spec, train=False)
        assert out.shape == (4,) and bool(jnp.all(jnp.isfinite(out)))
    with pytest.raises(ValueError, match="too small"):
        get_model("triplet-sonnet").init(jax.random.PRNGKey(0), model_preset("triplet-sonnet", "tiny"),
                                         FeatureSpec(fps=2.0))  # T = 12 frames: branch 1 collapses
    with pytest.raises(ValueError, match="expects diner windows"):
        cfg, m, v = _setup("triplet-sonnet")
        m.apply(v, _batch(FeatureSpec(fps=2.5)), cfg=cfg, spec=SPEC, train=False)


def test_l2_penalty_covers_sonnet_convs_only():
    cfg, m, v = _setup("triplet-sonnet", l2=0.5)
    p = v["params"]
    want = 0.5 * sum(float(jnp.sum(p[k]["kernel"] ** 2) + jnp.sum(p[k]["bias"] ** 2)) for k in p if "conv" in k)
    np.testing.assert_allclose(float(l2_penalty(p, cfg)), want, rtol=1e-5)
    assert want > 0
    cfg_t, _, vt = _setup("triplet-tcn", l2=0.5)
    assert float(l2_penalty(vt["params"], cfg_t)) == 0.0


def test_param_counts_and_describe_models():
    spec = FeatureSpec()
    text = describe_models("paper")
    for name in MODEL_NAMES:
        cfg = model_preset(name, "paper")
        v = jax.eval_shape(lambda: get_model(name).init(jax.random.PRNGKey(0), cfg, spec))
        assert f"| {name} |" in text and f"{param_count(v):,}" in text
        if "tcn" in name:  # independent count of keras-tcn's block + Dense
            cin, nf, k = spec.width * (3 if name.startswith("triplet") else 2), 50, 7
            want = 0
            for _ in cfg.tcn_dilations:
                want += k * cin * nf + nf + k * nf * nf + nf + (cin * nf + nf if cin != nf else 0)
                cin = nf
            assert param_count(v) == want + nf + 200 + 1
    assert model_preset("triplet-sonnet", "paper").w == 2.0
    with pytest.raises(ValueError):
        model_preset("triplet-sonnet", "huge")
    with pytest.raises(ValueError):
        ModelConfig(name="lstm")
    cfg = model_preset("couplet-tcn", "quick", conv_impl="im2col")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_tcn_is_causal_and_uses_last_step():
    cfg, m, v = _setup("triplet-tcn", dropout=0.0)
    batch = _batch()
    base, _ = m.apply(v, batch, cfg=cfg, spec=SPEC, train=False)
    # receptive field 1 + 2*(3-1)*(1+2) = 13 < T = 15: frames 0 and 1 cannot reach the last step
    assert tcn.receptive_field(cfg) == 13
    early = dict(batch, left=batch["left"].at[:, :2].add(10.0))
    np.testing.assert_allclose(m.apply(v, early, cfg=cfg, spec=SPEC, train=False)[0], base, rtol=1e-6, atol=1e-6)
    late = dict(batch, left=batch["left"].at[:, -1].add(10.0))
    assert not np.allclose(m.apply(v, late, cfg=cfg, spec=SPEC, train=False)[0], base)
