"""Linear probes of Q_vl per layer, and the held-out-paraphrase test of language understanding.

Probes are closed form. Ridge regression on standardised features X (n, D)::

    W = (X^T X + lambda I)^-1 X^T Y          Y: targets (regression) or one-hot labels (classification,
                                              predicted class = argmax X W: a least-squares classifier)

lambda is chosen from a small grid on a validation split *of the training episodes*; the score is
then measured once on held-out episodes (R^2 for regression, accuracy for classification).

Paraphrase test: for each task, embed its two held-out paraphrases (never used in training) with the
same pair of views and pool Q_vl; the task passes when the two are closer (cosine) to each other
than either is to any instruction (canonical or paraphrase) of any other task. A softer score: is
the nearest training instruction of a held-out paraphrase one of its own task's?
"""

from __future__ import annotations

import numpy as np
import torch

from trivla_min.sim.language import all_instructions, heldout_instructions
from trivla_min.system2.vlm import pool

LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


def _standardise(train: np.ndarray, *others: np.ndarray):
    mu, sd = train.mean(0), train.std(0) + 1e-6
    return [(x - mu) / sd for x in (train, *others)]


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    x1 = np.concatenate([x, np.ones((len(x), 1))], 1)  # bias column (regularised too; features are centred)
    return np.linalg.solve(x1.T @ x1 + lam * np.eye(x1.shape[1]), x1.T @ y)


def _predict(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], 1) @ w


def r2(y: np.ndarray, p: np.ndarray) -> float:
    """Coefficient of determination, variance-weighted over target columns: 1 - sum SSE / sum SS.

    (A plain mean over columns explodes on a coordinate that barely varies, e.g. a drawer's height.)
    """
    y, p = y.reshape(len(y), -1), p.reshape(len(p), -1)
    return float(1 - ((y - p) ** 2).sum() / (((y - y.mean(0)) ** 2).sum() + 1e-12))


def probe(
    x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray, y_te: np.ndarray, groups_tr: np.ndarray, classify: bool
) -> dict:
    """Fit on (x_tr, y_tr), pick lambda on the last 20% of training groups (episodes), score on (x_te, y_te)."""
    x_tr, x_te = np.asarray(x_tr, np.float64), np.asarray(x_te, np.float64)
    if classify:
        classes = np.unique(np.concatenate([y_tr, y_te]))
        enc = lambda y: (np.asarray(y)[:, None] == classes[None]).astype(np.float64)  # one-hot
        score = lambda y, p: float(np.mean(classes[p.argmax(1)] == y))
        t_tr = enc(y_tr)
    else:
        t_tr = np.asarray(y_tr, np.float64).reshape(len(y_tr), -1)
        score = r2
    uniq = np.unique(groups_tr)
    val_groups = uniq[int(0.8 * len(uniq)) :] if len(uniq) > 1 else uniq
    val = np.isin(groups_tr, val_groups)
    fit = ~val if (~val).any() else val
    a, b = _standardise(x_tr[fit], x_tr[val])
    best = max(LAMBDAS, key=lambda lam: score(y_tr[val], _predict(b, _ridge(a, t_tr[fit], lam))))
    a, b = _standardise(x_tr, x_te)
    w = _ridge(a, t_tr, best)
    return {"score": score(y_te, _predict(b, w)), "lambda": best, "metric": "accuracy" if classify else "r2"}


@torch.no_grad()
def pooled_layers(vlm, static, wrist, instructions, batch: int = 64) -> np.ndarray:
    """Pooled Q_vl of every kept layer: uint8 (F, 3, H, W) x 2 -> (K + 1, F, D), layer 0 = embeddings."""
    out = []
    for i in range(0, len(static), batch):
        hs, mask = vlm.all_layers(static[i : i + batch], wrist[i : i + batch], list(instructions[i : i + batch]))
        out.append(torch.stack([pool(h, mask) for h in hs]).numpy())
    return np.concatenate(out, 1)


@torch.no_grad()
def paraphrase_test(vlm, tasks: list[str], static: torch.Tensor, wrist: torch.Tensor, positions: str = "text") -> dict:
    """Per kept layer, two scores of the held-out paraphrases (see the module docstring):

    ``pass_fraction``: fraction of tasks whose two held-out paraphrases are closer to each other
    than either is to any instruction of any other task (strict). ``nearest_train_accuracy``:
    fraction of held-out paraphrases whose nearest *training* instruction (canonical + 2 training
    paraphrases of every task) belongs to their own task: what a policy conditioned on Q_vl needs.

    ``static``/``wrist``: one uint8 (1, 3, H, W) frame shown with every instruction. ``positions``:
    "text" pools the instruction tokens of the full prompt, "all" every valid position (images
    included), "text_only" runs [CLS] text [SEP] with no images (MiniLM's own sentence embedding
    at layer k, the reference).
    """
    if positions not in ("text", "all", "text_only"):
        raise ValueError(f"positions must be 'text', 'all' or 'text_only', got {positions!r}")
    texts, owner, held = [], [], []
    for ti, t in enumerate(tasks):
        for s in all_instructions(t):
            texts.append(s)
            owner.append(ti)
            held.append(s in heldout_instructions(t))
    owner, held = np.array(owner), np.array(held)
    n = len(texts)
    if positions == "text_only":
        k_max = len(vlm.lm.encoder.layer)
        per_layer = [vlm.text_states(texts, select_layer=k) for k in range(k_max + 1)]
    else:
        hs, mask = vlm.all_layers(static.expand(n, -1, -1, -1), wrist.expand(n, -1, -1, -1), texts)
        if positions == "text":
            lay = vlm.layout(texts)
            t0 = lay.segments["text"][0]
            keep = torch.zeros_like(mask)
            for i, n_t in enumerate(lay.text_lengths):
                keep[i, t0 : t0 + n_t] = True
            mask = keep
        per_layer = [(h, mask) for h in hs]
    train_idx = np.flatnonzero(~held)
    result = {"tasks": len(tasks), "positions": positions, "layers": []}
    for k, (h, mask) in enumerate(per_layer):
        e = torch.nn.functional.normalize(pool(h, mask), dim=-1).numpy()
        sim = e @ e.T
        passed, margins = [], []
        for ti in range(len(tasks)):
            p1, p2 = np.flatnonzero((owner == ti) & held)
            other = np.flatnonzero(owner != ti)
            worst = max(sim[p1, other].max(), sim[p2, other].max())
            margins.append(sim[p1, p2] - worst)
            passed.append(margins[-1] > 0)
        nearest = [owner[train_idx[np.argmax(sim[j, train_idx])]] == owner[j] for j in np.flatnonzero(held)]
        result["layers"].append(
            {"layer": k, "pass_fraction": float(np.mean(passed)), "mean_margin": float(np.mean(margins)),
             "nearest_train_accuracy": float(np.mean(nearest)),
             "failed": [tasks[i] for i in range(len(tasks)) if not passed[i]]}
        )  # fmt: skip
    return result


def paraphrase_similarity(vlm, tasks: list[str], static, wrist, layer: int | None = None) -> tuple[np.ndarray, list]:
    """Cosine similarity matrix of the held-out paraphrases (2 per task) at ``layer``, text-pooled; for figures."""
    texts = [s for t in tasks for s in heldout_instructions(t)]
    n = len(texts)
    with torch.no_grad():
        q, mask = vlm(static.expand(n, -1, -1, -1), wrist.expand(n, -1, -1, -1), texts, select_layer=layer)
    lay = vlm.layout(texts)
    t0 = lay.segments["text"][0]
    keep = torch.zeros_like(mask)
    for i, n_t in enumerate(lay.text_lengths):
        keep[i, t0 : t0 + n_t] = True
    e = torch.nn.functional.normalize(pool(q, keep), dim=-1).numpy()
    return e @ e.T, texts
