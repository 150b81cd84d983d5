"""Linear probes: do System 3's one-step features F_p carry the future?

A ridge probe (closed form) maps features of the CURRENT frame s_t to the hand position k steps
ahead, p_{t+k} (MetaWorld hand xyz from the robot state), and to the displacement
p_{t+k} - p_t; it is fitted on training episodes and scored on held-out ones (R^2 and RMSE in
metres). The same probe is fitted on three feature sets:

    one_step     F_p of both views (one UNet pass at t' = 1), average-pooled to 4 x 4 per frame
    clean_latent z(s_t) of both views (the autoencoder latent of the clean current frame)
    both         the two concatenated

    W = argmin ||X W - Y||^2 + lambda ||W||^2 = (X^T X + lambda I)^-1 X^T Y   (X standardised,
    solved in kernel form; lambda picked by 4-fold cross-validation over training EPISODES,
    never over held-out ones)
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from trivla_min.data.dataset import VIEWS
from trivla_min.system3.video import VideoModel


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination, pooled over output dimensions."""
    return float(1 - ((y - pred) ** 2).sum() / ((y - y.mean(0)) ** 2).sum())


def ridge_cv_predict(
    xtr: np.ndarray,
    ys: dict[str, np.ndarray],
    groups: np.ndarray,
    xte: np.ndarray,
    folds: int = 4,
    rel_lams=(1e-4, 1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0, 10.0),
) -> dict[str, tuple[np.ndarray, float]]:
    """Ridge in kernel (dual) form, one eigendecomposition per fold for all lambdas and targets::

        x standardised with the training mean / std,   K = X X^T,   alpha = (K + lambda I)^-1 (Y - mean Y)
        y_hat(x') = x' X^T alpha + mean Y             (= the primal ridge solution, any D)

    lambda = rel * trace(K) / N, picked per target by grouped k-fold over ``groups`` (episodes).
    Returns {target: (predictions on xte, lambda)}."""
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    a, b = (xtr - mu) / sd, (xte - mu) / sd
    K, Kte = a @ a.T, b @ a.T
    lams = np.array(rel_lams) * np.trace(K) / len(K)
    ug = np.unique(groups)
    fold = np.array([{g: i % folds for i, g in enumerate(ug)}[g] for g in groups])
    err = {name: np.zeros(len(lams)) for name in ys}
    for k in range(folds):
        tr, va = fold != k, fold == k
        if not va.any() or not tr.any():
            continue
        w, V = np.linalg.eigh(K[np.ix_(tr, tr)])
        kva = K[np.ix_(va, tr)] @ V
        for name, y in ys.items():
            ym = y[tr].mean(0)
            P = V.T @ (y[tr] - ym)
            for i, lam in enumerate(lams):
                err[name][i] += ((kva @ (P / (w + lam)[:, None]) + ym - y[va]) ** 2).sum()
    w, V = np.linalg.eigh(K)
    kte = Kte @ V
    out = {}
    for name, y in ys.items():
        lam = lams[int(np.argmin(err[name]))]
        ym = y.mean(0)
        out[name] = (kte @ ((V.T @ (y - ym)) / (w + lam)[:, None]) + ym, float(lam))
    return out


@torch.no_grad()
def probe_features(
    model: VideoModel, data, episodes: list[int], every: int = 3, batch: int = 64, pool: int = 4
) -> dict:
    """Features of current frames s_t (t = 0, every, 2 every, ...) of the given episodes.

    Returns {"one_step": (N, D1), "clean_latent": (N, D2), "episode": (N,), "t": (N,)}."""
    wins = [(ep, t) for ep in episodes for t in range(0, data.lengths[ep], every)]
    one, lat = [], []
    for i in range(0, len(wins), batch):
        chunk = wins[i : i + batch]
        views = {v: torch.stack([data.frames[ep][v][t] for ep, t in chunk]) for v in VIEWS}
        texts = [data.instructions[ep] for ep, _ in chunk]
        fp = model.features_views(views, texts)  # {view: (B, T, C, H_p, W_p)}
        one.append(torch.cat([F.adaptive_avg_pool3d(fp[v], (fp[v].shape[2], pool, pool)).flatten(1) for v in VIEWS], 1))
        lat.append(torch.cat([model.autoencoder.encode(views[v]).flatten(1) for v in VIEWS], 1))
    return {
        "one_step": torch.cat(one).numpy().astype(np.float64),  # (N, 2 views x T x C x pool x pool)
        "clean_latent": torch.cat(lat).numpy().astype(np.float64),  # (N, 2 views x 4 x 16 x 16)
        "episode": np.array([ep for ep, _ in wins]),
        "t": np.array([t for _, t in wins]),
    }


def hand_targets(data, feats: dict, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(future hand xyz p_{t+k}, displacement p_{t+k} - p_t), clamped at the episode end. (N, 3) each."""
    fut, cur = [], []
    for ep, t in zip(feats["episode"], feats["t"]):
        s = data.state[ep]
        fut.append(s[min(t + k, len(s) - 1), :3])
        cur.append(s[t, :3])
    fut, cur = np.array(fut, np.float64), np.array(cur, np.float64)
    return fut, fut - cur


def run_probes(model: VideoModel, data, ks=(4, 8, 16), every: int = 3, pool: int = 4) -> dict:
    """R^2 / RMSE on held-out episodes of the ridge probe per feature set, horizon k and target."""
    tr = probe_features(model, data, data.train, every=every, pool=pool)
    te = probe_features(model, data, data.heldout, every=max(1, every // 2), pool=pool)
    sets = {
        "one_step": lambda f: f["one_step"],
        "clean_latent": lambda f: f["clean_latent"],
        "both": lambda f: np.concatenate([f["one_step"], f["clean_latent"]], 1),
    }
    ytr, yte = {}, {}
    for k in ks:
        for i, target in enumerate(("position", "displacement")):
            ytr[(k, target)] = hand_targets(data, tr, k)[i]
            yte[(k, target)] = hand_targets(data, te, k)[i]
    out = {"n_train": int(len(tr["t"])), "n_heldout": int(len(te["t"])), "pool": pool, "dims": {}, "results": []}
    for name, fx in sets.items():
        xtr, xte = fx(tr), fx(te)
        out["dims"][name] = int(xtr.shape[1])
        preds = ridge_cv_predict(xtr, ytr, tr["episode"], xte)
        for (k, target), (pred, lam) in preds.items():
            y = yte[(k, target)]
            out["results"].append({
                "features": name, "k": int(k), "target": target, "r2": r2(y, pred),
                "rmse_m": float(np.sqrt(((y - pred) ** 2).sum(1).mean())), "lambda": lam,
            })  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------
# Probes that can tell (issue 31): intervals over episodes, baselines that see what F_p sees,
# targets a predictor can know, and a probe that reads F_p's tokens by attention as the policy does
# ---------------------------------------------------------------------------------------------


def bootstrap_r2(y: np.ndarray, preds: dict[str, np.ndarray], episodes: np.ndarray, n_boot: int = 1000,
                 seed: int = 0) -> dict[str, list[float]]:  # fmt: skip
    """95% percentile intervals of R^2 for each prediction, resampling held-out EPISODES (the
    unit that is independent; frames of one episode are not), the same draw for every prediction,
    plus ``"<a> - <b>"`` intervals of the paired differences of all pairs."""
    rng = np.random.default_rng(seed)
    ug = np.unique(episodes)
    rows = [np.flatnonzero(episodes == g) for g in ug]
    names = list(preds)
    draws = {n: [] for n in names}
    for _ in range(n_boot):
        idx = np.concatenate([rows[i] for i in rng.integers(0, len(ug), len(ug))])
        for n in names:
            draws[n].append(r2(y[idx], preds[n][idx]))
    out = {n: [float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5))] for n, v in draws.items()}
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            d = np.array(draws[a]) - np.array(draws[b])
            out[f"{a} - {b}"] = [float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))]
    return out


def attention_probe_predict(tok_tr: np.ndarray, y_tr: np.ndarray, tok_te: np.ndarray, queries: int = 4,
                            steps: int = 400, lr: float = 3e-3, weight_decay: float = 1e-2,
                            seed: int = 0) -> np.ndarray:  # fmt: skip
    """A small learned reader of a token set, as the policy's Video Former reads F_p::

        X' = X + P                                     X (N_tok, C) tokens, P learned positions
        Z = softmax(Q (X' W_k)^T / sqrt(d)) X' W_v    Q (queries, d) learned
        y_hat = W_o flatten(Z)

    trained with AdamW on standardised tokens and targets (full batch of training frames, fixed
    steps and weight decay: no selection on held-out episodes). tok_* (N, N_tok, C) -> (N_te, D_y)."""
    g = torch.Generator().manual_seed(seed)
    mu, sd = tok_tr.mean((0, 1)), tok_tr.std((0, 1)) + 1e-6
    ym, ys = y_tr.mean(0), y_tr.std(0) + 1e-9
    x = torch.as_tensor((tok_tr - mu) / sd, dtype=torch.float32)
    xt = torch.as_tensor((tok_te - mu) / sd, dtype=torch.float32)
    y = torch.as_tensor((y_tr - ym) / ys, dtype=torch.float32)
    c, d = x.shape[-1], 32
    params = {
        "pos": torch.zeros(x.shape[1], c),
        "q": torch.randn(queries, d, generator=g) * 0.1,
        "k": torch.randn(c, d, generator=g) / c**0.5,
        "v": torch.randn(c, d, generator=g) / c**0.5,
        "o": torch.randn(queries * d, y.shape[1], generator=g) / (queries * d) ** 0.5,
    }
    for p in params.values():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params.values(), lr=lr, weight_decay=weight_decay)

    def predict(tokens: torch.Tensor) -> torch.Tensor:
        tokens = tokens + params["pos"]
        att = torch.softmax(params["q"] @ (tokens @ params["k"]).transpose(1, 2) / d**0.5, -1)  # (N, Q, N_tok)
        return (att @ (tokens @ params["v"])).flatten(1) @ params["o"]

    for _ in range(steps):
        opt.zero_grad()
        F.mse_loss(predict(x), y).backward()
        opt.step()
    with torch.no_grad():
        return predict(xt).numpy().astype(np.float64) * ys + ym
