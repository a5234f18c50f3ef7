"""The trainable head of relocd_netvlad_512 in autograd-numpy, and the two tuple losses.

Head: 1x1 channel squash (W [32, 96], b [32]) of the backbone's features.13, per-location L2
normalisation, NetVLAD (Arandjelovic et al. 2016) with free soft-assignment w_k, b_k and
centres c_k (K=16), intra- and global L2 normalisation -- the same computation as
relocd_model._add_netvlad / reference_netvlad, so the trained arrays export unchanged.

Losses for a tuple (q, P_1..P_m, N_1..N_n) of unit descriptors (Kuse & Shen, "Learning
Whole-Image Descriptors for Real-time Loop Detection and Kidnap Recovery under Large Viewpoint
Difference"):
- all-pair:  sum_i sum_j max(0, <q,N_j> - <q,P_i> + margin)
- triplet (NetVLAD's, Arandjelovic et al.): sum_j max(0, <q,N_j> - min_i <q,P_i> + margin)
"""

import autograd.numpy as anp
import numpy as np

import relocd_model as rm

PARAMS = ("squash_weight", "squash_bias", "assign_weight", "assign_bias", "centroids")
LOSSES = ("all_pair", "triplet")


def coupled_init(head, features):
    """Initial parameters from a fitted head (PCA squash, k-means centres c_k): the paper's
    coupled NetVLAD initialisation w_k = 2 alpha c_k, b_k = -alpha |c_k|^2 (the soft assignment
    of -alpha |x - c_k|^2 for unit x), with alpha chosen so that on average the nearest centre
    gets 100x the weight of the second on `features` ([F, N, 96])."""
    w, b = head["squash_weight"].astype(np.float64), head["squash_bias"].astype(np.float64)
    c = head["centroids_512"].astype(np.float64)
    x = features.reshape(-1, features.shape[-1]).astype(np.float64) @ w.T + b
    x /= np.sqrt((x * x).sum(1, keepdims=True) + rm.NORM_EPS)
    scores = np.sort(2 * x @ c.T - (c * c).sum(1), axis=1)
    alpha = float(-np.log(0.01) / np.mean(scores[:, -1] - scores[:, -2]))
    params = {
        "squash_weight": w,
        "squash_bias": b,
        "assign_weight": 2 * alpha * c,
        "assign_bias": -alpha * (c * c).sum(1),
        "centroids": c.copy(),
    }
    return params, alpha


def describe(params, features, xp=anp):
    """Unit 512-D descriptors [B, 512] of backbone features [B, N, 96] (xp = autograd.numpy to
    differentiate, numpy to evaluate)."""
    s = xp.dot(features, params["squash_weight"].T) + params["squash_bias"]  # [B, N, 32]
    x = s / xp.sqrt(xp.sum(s * s, axis=2, keepdims=True) + rm.NORM_EPS)
    logits = xp.dot(x, params["assign_weight"].T) + params["assign_bias"]  # [B, N, K]
    logits = logits - xp.max(logits, axis=2, keepdims=True)
    e = xp.exp(logits)
    a = e / xp.sum(e, axis=2, keepdims=True)
    v = xp.einsum("bnk,bnd->bkd", a, x) - xp.sum(a, axis=1)[:, :, None] * params["centroids"][None]
    v = v / xp.sqrt(xp.sum(v * v, axis=2, keepdims=True) + rm.NORM_EPS)
    v = xp.reshape(v, (v.shape[0], -1))
    return v / xp.sqrt(xp.sum(v * v, axis=1, keepdims=True) + rm.NORM_EPS)


def tuple_losses(kind, q, p, n, margin, xp=anp):
    """Per-tuple losses [T] from descriptors q [T, D], p [T, m, D], n [T, n, D]."""
    dp = xp.einsum("td,tmd->tm", q, p)
    dn = xp.einsum("td,tnd->tn", q, n)
    if kind == "all_pair":
        return xp.sum(xp.maximum(0.0, dn[:, None, :] - dp[:, :, None] + margin), axis=(1, 2))
    if kind == "triplet":
        return xp.sum(xp.maximum(0.0, dn - xp.min(dp, axis=1, keepdims=True) + margin), axis=1)
    raise ValueError(f"unknown loss {kind!r} (one of {', '.join(LOSSES)})")


def batch_loss(params, features, tuples, kind, margin):
    """Mean tuple loss of a batch: features [U, N, 96] of the batch's distinct frames, tuples
    [T, 1 + m + n] indexing them (column 0 the query, then m positives, then n negatives)."""
    d = describe(params, features)
    m = (tuples.shape[1] - 1) // 2
    return anp.mean(tuple_losses(kind, d[tuples[:, 0]], d[tuples[:, 1:1 + m]], d[tuples[:, 1 + m:]], margin))


class AdaDelta:
    """AdaDelta (Zeiler 2012) with L2 weight decay added to the gradient and a learning-rate
    multiplier (1.0 is plain AdaDelta). Arrays named in `frozen` keep their initial values."""

    def __init__(self, params, rho, eps, weight_decay, frozen=()):
        self.rho, self.eps, self.weight_decay, self.frozen = rho, eps, weight_decay, set(frozen)
        self.g2 = {k: np.zeros_like(v) for k, v in params.items()}
        self.d2 = {k: np.zeros_like(v) for k, v in params.items()}

    def step(self, params, grads, lr):
        for k in params:
            if k in self.frozen:
                continue
            g = grads[k] + self.weight_decay * params[k]
            self.g2[k] = self.rho * self.g2[k] + (1 - self.rho) * g * g
            delta = -np.sqrt(self.d2[k] + self.eps) / np.sqrt(self.g2[k] + self.eps) * g
            self.d2[k] = self.rho * self.d2[k] + (1 - self.rho) * delta * delta
            params[k] = params[k] + lr * delta
