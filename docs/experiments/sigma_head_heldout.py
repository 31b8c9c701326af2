"""Experiment: retrain only the sigma head of the DR localizer on residuals it was not fitted on.

The sigma head of `localizer_dr.onnx` learned the training sessions' residuals, which the
position path overfits (train E ~2 m, validation 6-8 m), so its range sigma is 2.5-4 times
too small everywhere (docs/generalization.md). Here the stage-II checkpoint is loaded, every
parameter but the sigma head is frozen, and the head is trained by the same Gaussian NLL
(`models.localizer.sigma_nll`) on windows of the FIT half of rooftop-val-dr (one session of
each drone: seeds s4000, s4002, s4004; W uniform in [0.1, 2] s, alpha 1). The result is
saved as a checkpoint for `cuas export localizer`; its coverage is then measured by
`docs/experiments/learned_sigma_coverage.py --model ... --exclude s4000 s4002 s4004` on the
other half of rooftop-val-dr and on the held-out style.

    .venv/bin/python docs/experiments/sigma_head_heldout.py runs/loc_dr_sigma_s2/stage2_best.pt \
        runs/loc_dr_sigma_s2/sigma_heldout.pt --steps 300
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from models.dataset import WindowSampler, load_sessions  # noqa: E402
from models.features import FrontEnd  # noqa: E402
from models.localizer import sigma_nll  # noqa: E402
from models.train_localizer import load_checkpoint, save_checkpoint  # noqa: E402
from sim_harness.world.benchmarks import materialize_benchmark  # noqa: E402

FIT_SEEDS = ("s4000", "s4002", "s4004")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    model, extra = load_checkpoint(args.checkpoint)
    if model.sigma_net is None or model.direction is None:
        raise SystemExit(f"{args.checkpoint}: no sigma head")
    dirs = [d for d in materialize_benchmark("rooftop-val-dr", REPO / "data_cache")
            if any(s in Path(d).name for s in FIT_SEEDS)]
    front = FrontEnd(model.cfg.features, model.cfg.n_mics)
    sampler = WindowSampler(load_sessions(dirs, front, False), model.cfg.features)
    for p in model.parameters():
        p.requires_grad_(False)
    for p in model.sigma_net.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(model.sigma_net.parameters(), lr=args.lr)
    rng = np.random.default_rng(args.seed)
    model.train()
    for step in range(args.steps):
        W = rng.uniform(0.1, 2.0, args.batch_size)
        alpha = np.ones(args.batch_size, dtype=np.float32)
        bt = sampler.batch(rng, args.batch_size, W, alpha)
        p, sig = model.forward_features_with_sigma(bt.feats, bt.alpha, bt.n_valid)
        nll_u, nll_r = sigma_nll(p, sig, bt.target, model.direction.centre)
        loss = nll_u + nll_r
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.sigma_net.parameters(), 1.0)
        opt.step()
        if (step + 1) % 50 == 0:
            print(f"step {step + 1}: nll_u {float(nll_u):.3f} nll_r {float(nll_r):.3f}",
                  flush=True)
    model.eval()
    extra = {k: v for k, v in extra.items() if k not in ("model_state", "config")}
    extra["sigma_heldout"] = {"fit_sessions": [Path(d).name for d in dirs],
                              "steps": args.steps, "lr": args.lr, "seed": args.seed}
    save_checkpoint(args.out, model, extra)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
