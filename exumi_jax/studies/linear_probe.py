"""Closed-form linear probes: ridge regression and a one-hot ridge classifier, with the ridge
strength chosen by cross-validation over groups (episodes).

    result = fit_probe(x_train, y_train, groups, x_val, y_val, kind="regression")

Features are standardised with the training rows' mean and std; the targets are centred, so
the intercept is the training mean. The ridge strength is picked from ``LAMBDAS`` by K-fold
cross-validation over *groups* (the episodes), never over single rows: neighbouring chunks of
one episode are near copies, and a row-wise split would pick a ridge that only memorises them.

Regression reports ``rmse`` beside ``rmse_train_mean`` (every row predicted as the training
mean: the floor a useful feature must beat) and ``r2`` (``1 - mse / var`` of the validation
targets). A ``mask`` (same shape as ``y``) restricts each column to its valid rows (e.g. a
contact centre where there is contact). Classification (the label an integer class) predicts
the argmax of a ridge fit to one-hot targets and reports ``accuracy`` and ``f1`` (the positive
class's for two classes, macro over the training classes otherwise) beside ``chance_accuracy``
and ``chance_f1``: those of always predicting the training set's most frequent class. When the
validation rows hold one class only, ``informative`` is False: a constant prediction is then
right everywhere and no score can tell encoders apart.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["LAMBDAS", "ridge_fit", "fit_probe"]

LAMBDAS = tuple(float(x) for x in np.logspace(-3, 4, 8))


def _standardise(x_train: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    mean, std = x_train.mean(axis=0), x_train.std(axis=0)
    std = np.where(std > 1e-8, std, 1.0)  # constant features stay 0
    return [(x - mean) / std for x in (x_train, *others)]


def ridge_fit(x: np.ndarray, y: np.ndarray, lambdas=LAMBDAS) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(weights (D, K), intercept (K,))`` per ridge strength for standardised ``x (N, D)`` and
    targets ``y (N, K)`` (one SVD for all strengths)."""
    y_mean = y.mean(axis=0)
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    uty = u.T @ (y - y_mean)
    return [(vt.T @ ((s / (s**2 + lam))[:, None] * uty), y_mean) for lam in lambdas]


def _folds(groups: np.ndarray, k: int) -> list[np.ndarray]:
    """Boolean held-out masks of ``k`` folds that split the distinct groups."""
    names = np.unique(groups)
    k = min(k, len(names))
    return [np.isin(groups, names[i::k]) for i in range(k)]


def _choose_lambda(x, y, groups, k=4) -> float:
    """The ridge strength with the least held-out squared error over group folds (the largest
    strength when there is one group only: no held-out group to choose by)."""
    folds = _folds(groups, k)
    if len(folds) < 2:
        return LAMBDAS[-1]
    err = np.zeros(len(LAMBDAS))
    for held in folds:
        xs, xh = _standardise(x[~held], x[held])
        for i, (w, b) in enumerate(ridge_fit(xs, y[~held])):
            err[i] += np.sum(np.square(xh @ w + b - y[held]))
    return LAMBDAS[int(np.argmin(err))]


def _fit_predict(x_train, y_train, groups, x_val) -> tuple[np.ndarray, float]:
    lam = _choose_lambda(x_train, y_train, groups)
    xs, xv = _standardise(x_train, x_val)
    [(w, b)] = ridge_fit(xs, y_train, (lam,))
    return xv @ w + b, lam


def _regression(x_train, y_train, groups, x_val, y_val, m_train, m_val) -> dict[str, Any]:
    se, se_mean, var, n, lams = 0.0, 0.0, 0.0, 0, []
    for c in range(y_train.shape[1]):  # one fit per column: each has its own valid rows
        tr, va = m_train[:, c], m_val[:, c]
        if tr.sum() < 2 or va.sum() < 1:
            continue
        pred, lam = _fit_predict(x_train[tr], y_train[tr, c : c + 1], groups[tr], x_val[va])
        true = y_val[va, c]
        se += float(np.sum(np.square(pred[:, 0] - true)))
        se_mean += float(np.sum(np.square(y_train[tr, c].mean() - true)))
        var += float(np.sum(np.square(true - true.mean())))
        n += int(va.sum())
        lams.append(lam)
    if n == 0:
        raise ValueError("no valid rows to fit or score this probe on")
    return {
        "rmse": float(np.sqrt(se / n)),
        "rmse_train_mean": float(np.sqrt(se_mean / n)),
        "r2": float(1.0 - se / var) if var > 0 else float("nan"),
        "ridge_lambda": float(np.median(lams)),  # the median over the columns' choices
    }


def _f1(pred: np.ndarray, true: np.ndarray, cls) -> float:
    tp = float(np.sum((pred == cls) & (true == cls)))
    fp = float(np.sum((pred == cls) & (true != cls)))
    fn = float(np.sum((pred != cls) & (true == cls)))
    return 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0


def _f1_score(pred: np.ndarray, true: np.ndarray, classes: np.ndarray) -> float:
    if len(classes) == 2:
        return _f1(pred, true, classes[1])
    return float(np.mean([_f1(pred, true, c) for c in classes]))


def _classification(x_train, y_train, groups, x_val, y_val) -> dict[str, Any]:
    classes, counts = np.unique(y_train, return_counts=True)
    majority = classes[np.argmax(counts)]
    chance = np.full(len(y_val), majority)
    val_classes = np.unique(y_val)
    out = {
        "chance_accuracy": float(np.mean(chance == y_val)),
        "chance_f1": _f1_score(chance, y_val, classes),
        "classes": [int(c) for c in classes],
        "val_classes": [int(c) for c in val_classes],
        # one class in the validation rows: always saying it is right, so the score says nothing
        "informative": bool(len(val_classes) > 1),
    }
    if len(classes) < 2:  # one class only: the probe can only say that class
        pred, lam = chance, None
    else:
        onehot = (y_train[:, None] == classes[None]).astype(np.float64)
        scores, lam = _fit_predict(x_train, onehot, groups, x_val)
        pred = classes[np.argmax(scores, axis=1)]
    return {
        "accuracy": float(np.mean(pred == y_val)),
        "f1": _f1_score(pred, y_val, classes),
        **out,
        "ridge_lambda": lam,
    }


def fit_probe(
    x_train: np.ndarray,
    y_train: np.ndarray,
    groups: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    kind: str,
    mask_train: np.ndarray | None = None,
    mask_val: np.ndarray | None = None,
) -> dict[str, Any]:
    """One probe: features ``x (N, D)``, labels ``y (N, K)`` (regression, float; ``(N,)`` is one
    column) or ``(N,)`` integer classes (classification); ``groups (N,)`` the training rows'
    episodes for the cross-validation. Returns the metrics of the module docstring with
    ``n_train``, ``n_val``."""
    x_train, x_val = np.asarray(x_train, np.float64), np.asarray(x_val, np.float64)
    groups = np.asarray(groups)
    if kind == "regression":
        yt = np.asarray(y_train, np.float64).reshape(len(x_train), -1)
        yv = np.asarray(y_val, np.float64).reshape(len(x_val), -1)
        mt = np.ones(yt.shape, bool) if mask_train is None else np.reshape(mask_train, yt.shape)
        mv = np.ones(yv.shape, bool) if mask_val is None else np.reshape(mask_val, yv.shape)
        out = _regression(x_train, yt, groups, x_val, yv, mt, mv)
        return {"kind": kind, **out, "n_train": int(mt.any(1).sum()), "n_val": int(mv.any(1).sum())}
    if kind == "classification":
        out = _classification(x_train, np.asarray(y_train), groups, x_val, np.asarray(y_val))
        return {"kind": kind, **out, "n_train": len(x_train), "n_val": len(x_val)}
    raise ValueError(f"kind must be regression or classification, got {kind!r}")
