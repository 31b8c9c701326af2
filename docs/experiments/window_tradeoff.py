"""How much does the window length W buy, on the training flights and on rooftop-test?

Reads policy caches (models.policy_cache.PolicyCache, localizer outputs on the GRID_W x GRID_ALPHA
grid) and prints, at alpha = 1 over the steps with the drone present:

1. E(W) per cache (mean 3D error of the raw localizer output, m);
2. the reward-optimal fixed window of the paper's reward without its xi term,
   argmax_W  -lambda_e E(W) - lambda_w W~,  per cache;
3. a Q-binned rule fitted on the FIRST cache (the training cache): per bin of 0.05 in Q
   the reward-optimal grid window, then that rule applied to every cache (mean E, mean
   and std of W, L_t's window part W/2). The rule is what a policy that reads Q alone could
   at best learn from the training cache; it is not a shipped policy;
4. per flight, the median range ratio |p_hat| / |p_gt| at every grid window (how the
   learned range drifts with W).

Usage (the caches of `cuas train policy --cache-only`, see docs/ppo.md):

    .venv/bin/python docs/experiments/window_tradeoff.py \
        runs/policy/cache_rooftop-train_onnx_crossfit.npz \
        runs/policy/cache_rooftop-test_onnx.npz

The first cache must be a training cache; later ones are only reported on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gcs_plugin.loop.policy import W_MAX, W_MIN  # noqa: E402
from models.env import LAMBDA_E, LAMBDA_W  # noqa: E402
from models.policy_cache import PolicyCache, load_cache  # noqa: E402

N_BINS = 20


def present_errors(cache: PolicyCache) -> tuple[np.ndarray, np.ndarray]:
    """(S,) Q and (S, G_W) 3D error at the largest alpha of the grid, over present steps."""
    qs, es = [], []
    for f in cache.flights:
        m = f.present.astype(bool)
        p = f.p[m][:, :, -1].astype(np.float64)
        es.append(np.linalg.norm(p - f.truth[m][:, None, :], axis=-1))
        qs.append(f.Q[m])
    return np.concatenate(qs), np.concatenate(es)


def range_ratio_medians(cache: PolicyCache) -> list[tuple[str, np.ndarray]]:
    """Per flight (name, (G_W,) median |p_hat| / |p_gt| at the largest alpha) over present
    steps."""
    out = []
    for f in cache.flights:
        m = f.present.astype(bool)
        p = f.p[m][:, :, -1].astype(np.float64)
        r = np.linalg.norm(p, axis=-1) / np.linalg.norm(f.truth[m], axis=-1)[:, None]
        out.append((f.name, np.median(r, axis=0)))
    return out


def reward_of(E: np.ndarray, grid_W: np.ndarray) -> np.ndarray:
    """Mean reward without the xi term per grid window: (G_W,)."""
    w_tilde = (grid_W - W_MIN) / (W_MAX - W_MIN)
    return -LAMBDA_E * E - LAMBDA_W * w_tilde


def fit_q_rule(q: np.ndarray, E: np.ndarray, grid_W: np.ndarray, min_steps: int = 50
               ) -> np.ndarray:
    """(N_BINS,) grid index per Q bin: the reward-optimal window of that bin (bins with
    fewer than min_steps steps take the optimum over all steps)."""
    fallback = int(np.argmax(reward_of(E.mean(0), grid_W)))
    rule = np.full(N_BINS, fallback)
    b = np.clip((q * N_BINS).astype(int), 0, N_BINS - 1)
    for i in range(N_BINS):
        s = b == i
        if s.sum() >= min_steps:
            rule[i] = int(np.argmax(reward_of(E[s].mean(0), grid_W)))
    return rule


def plot_curves(names: list[str], curves: list[np.ndarray], grid_W: np.ndarray,
                path: Path) -> None:
    """E(W) per cache on a log W axis, one line each, written to path (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=120)
    for name, e in zip(names, curves, strict=True):
        ax.plot(grid_W, e, marker="o", ms=3, label=name.removeprefix("cache_"))
    ax.set_xscale("log")
    ax.set_xticks(grid_W[::2], [f"{w:g}" for w in grid_W[::2]])
    ax.set_xlabel("window W (s)")
    ax.set_ylabel("mean 3D error E (m), alpha 1")
    ax.set_title("Localizer error against window length, per policy cache")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("caches", nargs="+", help="policy cache .npz files, the training one first")
    ap.add_argument("--plot", type=Path, default=None,
                    help="also draw E(W) of every cache into this PNG")
    ns = ap.parse_args(argv)
    for c in ns.caches:
        if not Path(c).is_file():
            print(f"error: cache {c} does not exist (cuas train policy --cache-only)",
                  file=sys.stderr)
            return 2
    caches = [load_cache(c) for c in ns.caches]
    grid_W = caches[0].grid_W
    if any(not np.array_equal(c.grid_W, grid_W) for c in caches):
        print("error: the caches are on different window grids", file=sys.stderr)
        return 2
    print("W grid (s):      " + " ".join(f"{w:5.2f}" for w in grid_W))
    stats = [present_errors(c) for c in caches]
    for path, (_, E) in zip(ns.caches, stats, strict=True):
        e = E.mean(0)
        best = int(np.argmax(reward_of(e, grid_W)))
        print(f"\n{Path(path).name}: {E.shape[0]} present steps")
        print("  E(W) (m):      " + " ".join(f"{v:5.2f}" for v in e))
        print(f"  reward-optimal fixed W {grid_W[best]:.2f} s (E {e[best]:.3f} m); "
              f"E-optimal W {grid_W[int(np.argmin(e))]:.2f} s (E {e.min():.3f} m)")
    if ns.plot:
        plot_curves([Path(c).stem for c in ns.caches], [E.mean(0) for _, E in stats], grid_W,
                    ns.plot)
        print(f"plot: {ns.plot}")
    q0, E0 = stats[0]
    rule = fit_q_rule(q0, E0, grid_W)
    print(f"\nQ-binned rule fitted on {Path(ns.caches[0]).name} (bins of {1 / N_BINS:.2f}):")
    print("  W per bin (s): " + " ".join(f"{grid_W[i]:.2f}" for i in rule))
    for path, (q, E) in zip(ns.caches, stats, strict=True):
        idx = rule[np.clip((q * N_BINS).astype(int), 0, N_BINS - 1)]
        w = grid_W[idx]
        e = E[np.arange(E.shape[0]), idx]
        print(f"  on {Path(path).name}: E {e.mean():.3f} m, W {w.mean():.3f} +- {w.std():.3f} s, "
              f"W/2 {w.mean() / 2:.3f} s")
    print("\nmedian range ratio |p_hat| / |p_gt| per flight and W:")
    for path, c in zip(ns.caches, caches, strict=True):
        print(f"  {Path(path).name}")
        for name, r in range_ratio_medians(c):
            print(f"    {name[:44]:44s} " + " ".join(f"{v:4.2f}" for v in r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
