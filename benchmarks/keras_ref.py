"""Keras 3 (TensorFlow backend) references for the parity tests and the benchmark.

- :func:`build_keras_sonnet`: Triplet/Couplet-SoNNET written layer by layer after the reference
  pipeline (empriselab/social-dining, src/models/interleaved_net.py), with layer names equal to this
  project's parameter names.
- :func:`build_keras_tcn`: keras-tcn's ``tcn.TCN`` block + bite concat + Dense 1 (the reference).
- :func:`jax_to_keras_sonnet` / :func:`jax_to_keras_tcn`: copy a JAX variables dict into the Keras
  model (identical weights incl. BN moving statistics).

Needs the ``[keras]`` extra (tensorflow-cpu, keras, keras-tcn). Outputs are logits (no sigmoid).
"""

from __future__ import annotations

import os

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402


def _keras():
    import keras  # noqa: F401

    return keras


def build_keras_sonnet(cfg, spec, triplet: bool = True):
    from sonnet_jax.models.sonnet import check_spec, filters, small_input_rules

    keras = _keras()
    L = keras.layers
    check_spec(spec, cfg, triplet)
    T, F = spec.frames, spec.width
    k, pool = small_input_rules(F)
    f32, f16, f8 = filters(cfg.w)
    reg = keras.regularizers.l2(cfg.l2) if cfg.l2 > 0 else None

    def conv(name, c, kk, stride=1, padding="same"):
        return L.Conv2D(
            c,
            kk,
            strides=stride,
            padding=padding,
            activation="relu",
            kernel_initializer="he_normal",
            kernel_regularizer=reg,
            bias_regularizer=reg,
            name=name,
        )

    def bn(name):
        return L.BatchNormalization(momentum=0.99, epsilon=1e-3, name=name)

    def mp(x):
        return L.MaxPooling2D(pool)(x) if pool > 1 else x

    xl = keras.Input((T, F, 1), name="left")
    xr = keras.Input((T, F, 1), name="right")
    xt = keras.Input((T, F, 1), name="target")
    xb = keras.Input((2,), name="bite")
    a0 = bn("bn_x1")(xl)
    a1 = bn("bn_a1")(conv("conv_a1", f32, k)(a0))
    a2 = bn("bn_a2")(conv("conv_a2", f32, k)(a1))
    a3 = bn("bn_a3")(conv("conv_a3", f32, k)(a2))
    b0 = bn("bn_x2")(xr)
    b1 = bn("bn_b1")(conv("conv_b1", f32, k)(b0 + a1 + a3))  # 1-channel b0 broadcasts
    b2 = bn("bn_b2")(conv("conv_b2", f32, k)(b1 + a2))
    b3 = bn("bn_b3")(conv("conv_b3", f32, k)(b2 + a3))
    r = bn("bn_ar1")(mp(conv("conv_ar", f16, k, 2, "valid")(a3)))
    flats = [L.Flatten()(bn("bn_ar2")(mp(conv("conv_ar2", f8, 1, 2, "valid")(r))))]
    r = bn("bn_br1")(mp(b3))
    flats.append(L.Flatten()(bn("bn_br2")(mp(conv("conv_br", f8, 1, 2, "valid")(r)))))
    inputs = [xl, xr]
    if triplet:
        c0 = bn("bn_x3")(xt)
        c1 = bn("bn_c1")(conv("conv_c1", f32, k)(c0 + b1 + b3))
        c2 = bn("bn_c2")(conv("conv_c2", f32, k)(c1 + b2))
        c3 = bn("bn_c3")(conv("conv_c3", f32, k)(c2 + b3))
        r = bn("bn_cr1")(mp(conv("conv_cr", f16, k, 2, "valid")(c3)))
        flats.append(L.Flatten()(bn("bn_cr2")(mp(r))))
        inputs.append(xt)
    if spec.use_bite:
        flats.append(L.Concatenate()([xb] * cfg.gamma) if cfg.gamma > 1 else xb)
        inputs.append(xb)
    h = L.Concatenate()(flats)
    h = L.Dropout(cfg.dropout)(L.Dense(32, activation="relu", name="dense1")(h))
    h = L.Dropout(cfg.dropout)(L.Dense(8, activation="relu", name="dense2")(h))
    h = bn("bn_head")(h)
    out = L.Dense(1, name="out")(h)
    return keras.Model(inputs, out, name="triplet_sonnet" if triplet else "couplet_sonnet")


def jax_to_keras_sonnet(model, variables):
    p, s = variables["params"], variables["batch_stats"]
    for layer in model.layers:
        n = layer.name
        if n in s:  # BatchNormalization
            layer.set_weights(
                [np.asarray(p[n]["scale"]), np.asarray(p[n]["bias"]), np.asarray(s[n]["mean"]), np.asarray(s[n]["var"])]
            )
        elif n in p:
            layer.set_weights([np.asarray(p[n]["kernel"]), np.asarray(p[n]["bias"])])


def sonnet_inputs(batch, triplet: bool = True, use_bite: bool = True):
    out = [batch["left"][..., None], batch["right"][..., None]]
    if triplet:
        out.append(batch["target"][..., None])
    if use_bite:
        out.append(batch["bite"])
    return [np.asarray(a, np.float32) for a in out]


def build_keras_tcn(cfg, spec, triplet: bool = True):
    keras = _keras()
    from tcn import TCN

    L = keras.layers
    n = 3 if triplet else 2
    xs = keras.Input((spec.frames, n * spec.width), name="frames")
    xb = keras.Input((2,), name="bite")
    t = TCN(
        nb_filters=cfg.tcn_filters,
        kernel_size=cfg.tcn_kernel,
        nb_stacks=1,
        dilations=list(cfg.tcn_dilations),
        padding="causal",
        use_skip_connections=True,
        dropout_rate=cfg.dropout,
        return_sequences=False,
        activation="relu",
        kernel_initializer="he_normal",
        use_batch_norm=False,
        use_layer_norm=False,
        name="tcn",
    )(xs)
    inputs = [xs]
    if spec.use_bite:
        t = L.Concatenate()([t] + [xb] * cfg.gamma)
        inputs.append(xb)
    out = L.Dense(1, name="out")(t)
    return keras.Model(inputs, out)


def jax_to_keras_tcn(model, variables):
    p = variables["params"]
    tcn_layer = model.get_layer("tcn")
    for i, blk in enumerate(tcn_layer.residual_blocks):
        q = p[f"block{i}"]
        convs = [ly for ly in blk.layers if ly.__class__.__name__ == "Conv1D"]
        assert len(convs) == 2, convs
        for j, c in enumerate(convs):
            c.set_weights([np.asarray(q[f"conv{j}"]["kernel"])[:, 0], np.asarray(q[f"conv{j}"]["bias"])])
        if "match" in q:
            blk.shape_match_conv.set_weights([np.asarray(q["match"]["kernel"])[:, 0], np.asarray(q["match"]["bias"])])
        else:
            assert not blk.shape_match_conv.get_weights()
    model.get_layer("out").set_weights([np.asarray(p["out"]["kernel"]), np.asarray(p["out"]["bias"])])


def tcn_inputs(batch, triplet: bool = True, use_bite: bool = True):
    names = ("target", "left", "right") if triplet else ("left", "right")
    out = [np.concatenate([np.asarray(batch[k], np.float32) for k in names], axis=-1)]
    if use_bite:
        out.append(np.asarray(batch["bite"], np.float32))
    return out
