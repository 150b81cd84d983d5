"""Linear probes: do System 3's one-step features F_p carry the future?

A ridge probe (closed form) maps features of the CURRENT frame s_t to the hand position k steps
ahead, p_{t+k} (MetaWorld hand xyz from the robot state), and to the displacement
p_{t+k} - p_t; it is fitted on training episodes and scored on held-out ones (R^2 and RMSE in
metres). The same probe is fitted on three feature sets:

    one_step     F_p of both views (one UNet pass at t' = 1), average-pooled to 2 x 2 per frame
    clean_latent z(s_t) of both views (the autoencoder latent of the clean current frame)
    both         the two concatenated

    W = argmin ||X W - Y||^2 + lambda ||W||^2 = (X^T X + lambda I)^-1 X^T Y   (X standardised,
    lambda picked by 4-fold cross-validation over training EPISODES, never over held-out ones)
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from trivla_min.dataset import VIEWS
from trivla_min.video import VideoModel


def ridge_fit(x: np.ndarray, y: np.ndarray, lam: float) -> dict:
    """Closed-form ridge on standardised x with an unpenalised intercept. x (N, D), y (N, K)."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xs = (x - mu) / sd
    ym = y.mean(0)
    n, d = xs.shape
    if d <= n:
        w = np.linalg.solve(xs.T @ xs + lam * np.eye(d), xs.T @ (y - ym))
    else:  # dual form: W = X^T (X X^T + lambda I)^-1 Y
        w = xs.T @ np.linalg.solve(xs @ xs.T + lam * np.eye(n), y - ym)
    return {"mu": mu, "sd": sd, "w": w, "b": ym, "lam": lam}


def ridge_predict(p: dict, x: np.ndarray) -> np.ndarray:
    return ((x - p["mu"]) / p["sd"]) @ p["w"] + p["b"]


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination, pooled over output dimensions."""
    return float(1 - ((y - pred) ** 2).sum() / ((y - y.mean(0)) ** 2).sum())


def ridge_cv(x, y, groups, lams=(1e0, 1e1, 1e2, 1e3, 1e4, 1e5), folds: int = 4) -> dict:
    """Pick lambda by grouped k-fold (groups = episode ids), refit on all of (x, y)."""
    ug = np.unique(groups)
    fold_of = {g: i % folds for i, g in enumerate(ug)}
    f = np.array([fold_of[g] for g in groups])
    best = None
    for lam in lams:
        err = 0.0
        for k in range(folds):
            tr, va = f != k, f == k
            if not va.any() or not tr.any():
                continue
            p = ridge_fit(x[tr], y[tr], lam)
            err += ((ridge_predict(p, x[va]) - y[va]) ** 2).sum()
        if best is None or err < best[0]:
            best = (err, lam)
    return ridge_fit(x, y, best[1])


@torch.no_grad()
def probe_features(model: VideoModel, data, episodes: list[int], every: int = 3, batch: int = 64) -> dict:
    """Features of current frames s_t (t = 0, every, 2 every, ...) of the given episodes.

    Returns {"one_step": (N, D1), "clean_latent": (N, D2), "episode": (N,), "t": (N,)}."""
    wins = [(ep, t) for ep in episodes for t in range(0, data.lengths[ep], every)]
    one, lat = [], []
    for i in range(0, len(wins), batch):
        chunk = wins[i : i + batch]
        views = {v: torch.stack([data.frames[ep][v][t] for ep, t in chunk]) for v in VIEWS}
        texts = [data.instructions[ep] for ep, _ in chunk]
        fp = model.features_views(views, texts)  # {view: (B, T, C, H_p, W_p)}
        one.append(torch.cat([F.adaptive_avg_pool3d(fp[v], (fp[v].shape[2], 2, 2)).flatten(1) for v in VIEWS], 1))
        lat.append(torch.cat([model.autoencoder.encode(views[v]).flatten(1) for v in VIEWS], 1))
    return {
        "one_step": torch.cat(one).numpy().astype(np.float64),
        "clean_latent": torch.cat(lat).numpy().astype(np.float64),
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


def run_probes(model: VideoModel, data, ks=(4, 8, 16), every: int = 3) -> dict:
    """R^2 / RMSE on held-out episodes of the ridge probe per feature set and horizon k."""
    tr = probe_features(model, data, data.train, every=every)
    te = probe_features(model, data, data.heldout, every=max(1, every // 2))
    sets = {"one_step": "one_step", "clean_latent": "clean_latent", "both": None}

    def X(f, name):
        return np.concatenate([f["one_step"], f["clean_latent"]], 1) if sets[name] is None else f[sets[name]]

    out = {"n_train": int(len(tr["t"])), "n_heldout": int(len(te["t"])), "dims": {}, "results": []}
    for name in sets:
        out["dims"][name] = int(X(tr, name).shape[1])
        for k in ks:
            for target in ("position", "displacement"):
                ytr = hand_targets(data, tr, k)[0 if target == "position" else 1]
                yte = hand_targets(data, te, k)[0 if target == "position" else 1]
                p = ridge_cv(X(tr, name), ytr, tr["episode"])
                pred = ridge_predict(p, X(te, name))
                out["results"].append({
                    "features": name, "k": int(k), "target": target, "r2": r2(yte, pred),
                    "rmse_m": float(np.sqrt(((yte - pred) ** 2).sum(1).mean())), "lambda": p["lam"],
                })  # fmt: skip
    return out
