"""JAX (jit) version of host-train's update, for the speed comparison in `host-train bench`.

The same model and batch as host-train: encoder, LayerNorm-GRU RSSM with S x C categorical
latents (1% unimix, straight-through samples), decoder, two-hot reward head, continuation
head, KL balancing with free bits, Adam with global-norm clipping; imagination of 15 steps
from N starts with the actor, lambda-returns from a slow critic, REINFORCE actor loss with
entropy bonus (or, with --actor-grad backprop, the
returns differentiated through the imagined dynamics), two-hot critic loss. Not part of the test suite.

usage: python jax_rssm_bench.py [--deter 256 --hidden 256 --groups 16 --classes 16 --starts 1024 --reps 5]
Prints JSON: milliseconds per world-model step and per actor-critic step (medians).
"""
import argparse
import json
import time

import jax
import jax.numpy as jnp

p = argparse.ArgumentParser()
p.add_argument("--obs", type=int, default=17)
p.add_argument("--act", type=int, default=6)
p.add_argument("--deter", type=int, default=256)
p.add_argument("--hidden", type=int, default=256)
p.add_argument("--groups", type=int, default=16)
p.add_argument("--classes", type=int, default=16)
p.add_argument("--batch", type=int, default=16)
p.add_argument("--length", type=int, default=64)
p.add_argument("--starts", type=int, default=1024)
p.add_argument("--horizon", type=int, default=15)
p.add_argument("--reps", type=int, default=5)
p.add_argument("--actor-grad", choices=["reinforce", "backprop"], default="reinforce")
a = p.parse_args()
O, A, T, H, S, C = a.obs, a.act, a.deter, a.hidden, a.groups, a.classes
Z, F, BINS = S * C, T + S * C, 255
bins = jnp.linspace(-20.0, 20.0, BINS)


def dense(key, out, inp):
    return jax.random.uniform(key, (out, inp), minval=-1, maxval=1) / jnp.sqrt(inp)


def head(key, out, inp):
    k1, k2 = jax.random.split(key)
    return {"w1": dense(k1, H, inp), "g": jnp.ones(H), "b": jnp.zeros(H), "w2": dense(k2, out, H), "b2": jnp.zeros(out)}


keys = jax.random.split(jax.random.PRNGKey(0), 12)
wm = {
    "enc": {"w": dense(keys[0], H, O), "g": jnp.ones(H), "b": jnp.zeros(H)},
    "img": {"w": dense(keys[1], H, Z + A), "g": jnp.ones(H), "b": jnp.zeros(H)},
    "gru": {"w": dense(keys[2], 3 * T, H + T), "g": jnp.ones(3 * T), "b": jnp.zeros(3 * T)},
    "prior": head(keys[3], Z, T),
    "post": head(keys[4], Z, T + H),
    "dec": head(keys[5], O, F),
    "rew": head(keys[6], BINS, F),
    "cont": head(keys[7], 1, F),
}
actor = head(keys[8], 2 * A, F)
critic = head(keys[9], BINS, F)


def ln(x, g, b):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / jnp.sqrt(v + 1e-3) * g + b


def mlp(p, x):
    return jax.nn.silu(ln(x @ p["w1"].T, p["g"], p["b"])) @ p["w2"].T + p["b2"]


def probs(logits):
    p_ = jax.nn.softmax(logits.reshape(logits.shape[:-1] + (S, C)), -1)
    return 0.99 * p_ + 0.01 / C


def sample(key, pr):
    idx = jax.random.categorical(key, jnp.log(pr))
    hard = jax.nn.one_hot(idx, C)
    return (hard + pr - jax.lax.stop_gradient(pr)).reshape(pr.shape[:-2] + (Z,))


def transition(p, h, z, act):
    x = jax.nn.silu(ln(jnp.concatenate([z, act], -1) @ p["img"]["w"].T, p["img"]["g"], p["img"]["b"]))
    g = ln(jnp.concatenate([x, h], -1) @ p["gru"]["w"].T, p["gru"]["g"], p["gru"]["b"])
    r, c, u = jnp.split(g, 3, -1)
    u = jax.nn.sigmoid(u - 1)
    return u * jnp.tanh(jax.nn.sigmoid(r) * c) + (1 - u) * h


def symlog(x):
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def two_hot(y):
    y = jnp.clip(symlog(y), -20, 20)
    k = jnp.clip(jnp.searchsorted(bins, y, side="right") - 1, 0, BINS - 2)
    w = (y - bins[k]) / (bins[k + 1] - bins[k])
    return jax.nn.one_hot(k, BINS) * (1 - w)[..., None] + jax.nn.one_hot(k + 1, BINS) * w[..., None]


def decode_two_hot(logits):
    e = (jax.nn.softmax(logits, -1) * bins).sum(-1)
    return jnp.sign(e) * jnp.expm1(jnp.abs(e))


def kl(p_, q):
    return (p_ * (jnp.log(p_) - jnp.log(q))).sum((-1, -2))


def wm_loss(p, batch, key):
    obs, act, rew, cont = batch
    target = symlog(obs)
    embed = jax.nn.silu(ln(target @ p["enc"]["w"].T, p["enc"]["g"], p["enc"]["b"]))
    B = obs.shape[0]

    def step(carry, inp):
        h, z, k = carry
        e, a_ = inp
        k, sk = jax.random.split(k)
        h = transition(p, h, z, a_)
        pri = probs(mlp(p["prior"], h))
        pos = probs(mlp(p["post"], jnp.concatenate([h, e], -1)))
        z = sample(sk, pos)
        return (h, z, k), (h, z, pri, pos)

    init = (jnp.zeros((B, T)), jnp.zeros((B, Z)), key)
    _, (hs, zs, pri, pos) = jax.lax.scan(step, init, (embed.swapaxes(0, 1), act.swapaxes(0, 1)))
    feat = jnp.concatenate([hs, zs], -1).swapaxes(0, 1)
    pri, pos = pri.swapaxes(0, 1), pos.swapaxes(0, 1)
    dec = ((mlp(p["dec"], feat) - target) ** 2).sum(-1).mean()
    r = -(jax.nn.log_softmax(mlp(p["rew"], feat), -1) * two_hot(rew)).sum(-1).mean()
    lc = mlp(p["cont"], feat)[..., 0]
    c = (jax.nn.softplus(lc) - cont * lc).mean()
    dyn = jnp.maximum(1.0, kl(jax.lax.stop_gradient(pos), pri)).mean()
    rep = jnp.maximum(1.0, kl(pos, jax.lax.stop_gradient(pri))).mean()
    loss = dec + r + c + 0.5 * dyn + 0.1 * rep
    return loss, (jax.lax.stop_gradient(hs.reshape(-1, T)), jax.lax.stop_gradient(zs.reshape(-1, Z)))


def adam(params, grads, state, lr, clip):
    m, v, t = state
    norm = jnp.sqrt(sum(jnp.sum(g ** 2) for g in jax.tree_util.tree_leaves(grads)))
    scale = jnp.minimum(1.0, clip / (norm + 1e-12))
    grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
    t = t + 1
    m = jax.tree_util.tree_map(lambda m_, g: 0.9 * m_ + 0.1 * g, m, grads)
    v = jax.tree_util.tree_map(lambda v_, g: 0.999 * v_ + 0.001 * g * g, v, grads)
    c1, c2 = 1 - 0.9 ** t, 1 - 0.999 ** t
    params = jax.tree_util.tree_map(lambda p_, m_, v_: p_ - lr * (m_ / c1) / (jnp.sqrt(v_ / c2) + 1e-8), params, m, v)
    return params, (m, v, t)


def zeros_like(t):
    return (jax.tree_util.tree_map(jnp.zeros_like, t), jax.tree_util.tree_map(jnp.zeros_like, t), 0)


@jax.jit
def wm_update(p, st, batch, key):
    (loss, starts), g = jax.value_and_grad(wm_loss, has_aux=True)(p, batch, key)
    p, st = adam(p, g, st, 3e-4, 1000.0)
    return p, st, loss, starts


BACKPROP = a.actor_grad == "backprop"
sg = (lambda x: x) if BACKPROP else jax.lax.stop_gradient


def imagine(wmp, ap, h, z, key):
    def step(carry, _):
        h, z, k = carry
        k, k1, k2 = jax.random.split(k, 3)
        feat = jnp.concatenate([h, z], -1)
        y = mlp(ap, sg(feat))
        mean, std = jnp.tanh(y[:, :A]), 0.9 * jax.nn.sigmoid(y[:, A:] + 2) + 0.1
        # backprop: the reparameterised action carries the actor's gradient into the dynamics.
        raw = sg(mean + std * jax.random.normal(k1, mean.shape))
        logp = (-0.5 * ((raw - mean) / std) ** 2 - jnp.log(std) - 0.9189385).sum(-1)
        ent = jnp.log(std).sum(-1)
        h2 = transition(wmp, h, z, jnp.clip(raw, -1, 1))
        z2 = sample(k2, probs(mlp(wmp["prior"], h2)))
        return (sg(h2), sg(z2), k), (feat, logp, ent)

    (hN, zN, _), (feats, logps, ents) = jax.lax.scan(step, (h, z, key), None, length=a.horizon)
    return jnp.concatenate([feats, jnp.concatenate([hN, zN], -1)[None]], 0), logps, ents


def ac_loss(params, wmp, slow, h, z, key):
    ap, cp = params
    feats, logps, ents = imagine(wmp, ap, h, z, key)
    rew = decode_two_hot(mlp(wmp["rew"], feats[1:]))
    cont = jax.nn.sigmoid(mlp(wmp["cont"], feats[1:])[..., 0])
    val = decode_two_hot(mlp(slow, feats))

    def ret(nxt, x):
        r, c, v1 = x
        out = r + 0.997 * c * (0.05 * v1 + 0.95 * nxt)
        return out, out

    _, rets = jax.lax.scan(ret, val[-1], (rew, cont, val[1:]), reverse=True)
    w = jax.lax.stop_gradient(jnp.cumprod(jnp.concatenate([jnp.ones_like(cont[:1]), cont[:-1]], 0), 0))
    scale = jax.lax.stop_gradient(jnp.maximum(1.0, jnp.percentile(rets, 95) - jnp.percentile(rets, 5)))
    if BACKPROP:
        actor = (w * (-rets / scale - 3e-4 * ents)).mean()
    else:
        adv = (jax.lax.stop_gradient(rets) - val[:-1]) / scale
        actor = (w * (-logps * adv - 3e-4 * ents)).mean()
    rets = jax.lax.stop_gradient(rets)
    critic = (w * -(jax.nn.log_softmax(mlp(cp, jax.lax.stop_gradient(feats[:-1])), -1) * two_hot(rets)).sum(-1)).mean()
    return actor + critic


@jax.jit
def ac_update(params, st, wmp, slow, h, z, key):
    g = jax.grad(ac_loss)(params, wmp, slow, h, z, key)
    params, st = adam(params, g, st, 8e-5, 100.0)
    slow = jax.tree_util.tree_map(lambda s, c: 0.98 * s + 0.02 * c, slow, params[1])
    return params, st, slow


key = jax.random.PRNGKey(1)
B, L = a.batch, a.length
batch = (
    jax.random.normal(key, (B, L, O)),
    jax.random.uniform(key, (B, L, A), minval=-1, maxval=1),
    jax.random.normal(key, (B, L)),
    jnp.ones((B, L)),
)
wst, acp = zeros_like(wm), (actor, critic)
ast, slow = zeros_like(acp), critic
wm_times, ac_times = [], []
for rep in range(a.reps + 1):
    key, k1, k2, k3 = jax.random.split(key, 4)
    t0 = time.perf_counter()
    wm, wst, loss, (hs, zs) = wm_update(wm, wst, batch, k1)
    loss.block_until_ready()
    t1 = time.perf_counter()
    idx = jax.random.randint(k3, (a.starts,), 0, hs.shape[0])
    acp, ast, slow = ac_update(acp, ast, wm, slow, hs[idx], zs[idx], k2)
    jax.tree_util.tree_leaves(slow)[0].block_until_ready()
    t2 = time.perf_counter()
    if rep > 0:  # the first repetition compiles
        wm_times.append((t1 - t0) * 1e3)
        ac_times.append((t2 - t1) * 1e3)
wm_times.sort()
ac_times.sort()
print(json.dumps({
    "jax": jax.__version__, "deter": T, "hidden": H, "latents": f"{S}x{C}", "starts": a.starts,
    "actor_grad": a.actor_grad, "world_model_ms": wm_times[len(wm_times) // 2], "actor_critic_ms": ac_times[len(ac_times) // 2],
}))
