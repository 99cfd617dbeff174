"""Where a model's what-if error sits, and what its factual accuracy leaves reachable.

For one model on simulated counterfactual data (``pdpp-eval``'s pairs, tokens and what-if terms,
CONTRACT.md), the RE_ratio of the predicted reactions read out in other ways than the metric's:

- ``metric``: the most likely scene under k_cf minus the one under k_fac (what ``pdpp-eval`` scores);
- ``exact endpoints``: the same, conditioned on the ego's true factual and counterfactual
  endpoints instead of the nearest Stage 1 tokens (what token quantisation costs);
- ``factual-WTA mode``: each agent's marginal closest to its factual future, under both tokens
  (the marginal the reaction loss trains; needs the future, so not a predictor);
- ``mode-mean``: each agent's probability-weighted mean marginal under both tokens (k_fac's mode
  probabilities);
- ``best scene pair``: per agent, the best of the 36 (k_fac scene, k_cf scene) pairs (a bound on
  what choosing scenes could win).

And the headroom of ``cf_minADE_kcf_reacting / cf_minADE_kfac_reacting``: the model's k_fac scenes
plus ``alpha`` times the *true* reaction as its k_cf scenes (alpha = 1: a perfect what-if on the
model's factual accuracy), with the RE_ratio that has.

    .venv/bin/python benchmarks/whatif_headroom.py --model models/pdpp_sim.pt --data data/cf_test
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pdpp_ros.evaluate.evaluation import batch_arrays, iterate_batches, take  # noqa: E402
from pdpp_ros.evaluate.whatif import _top as top_scene  # noqa: E402
from pdpp_ros.evaluate.whatif import last_valid_position, pair_terms, whatif_tokens  # noqa: E402
from pdpp_ros.model.backend import load_predictor  # noqa: E402
from pdpp_ros.shards import ShardDataset  # noqa: E402

ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)


def one_scene(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, N, T, 2) as one scene of probability 1: ((P, 1, N, T, 2), (P, 1))."""
    return x[:, None], np.ones((len(x), 1))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/pdpp_sim.pt")
    p.add_argument("--data", default="data/cf_test")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load_predictor(Path(args.model), "torch", device="cpu")
    data = ShardDataset(args.data)
    s: dict[str, float] = defaultdict(float)
    gains: list[np.ndarray] = []

    def pool(name: str, t: dict, reacting: np.ndarray) -> None:
        s[name + "|re"] += t["re"][reacting].sum()

    for _, batch in iterate_batches(data, args.batch_size, None):
        valid = batch.cf_valid.cpu().numpy()
        if not valid.any():
            continue
        arrays = batch_arrays(batch)
        wi = model.predict(batch, return_marginals=True).numpy()
        b, k = np.nonzero(valid)
        pair = take(arrays, b)
        cf_all, cfm_all = batch.cf_future.cpu().numpy(), batch.cf_future_mask.cpu().numpy()
        cff, cfm = cf_all[b, k], cfm_all[b, k]
        fut, fm = arrays["future"][b], arrays["future_mask"][b]
        k_fac, k_cf = whatif_tokens(wi["intent_xy"][b], fut, fm, cff, cfm)
        sc, pr = wi["scenes"], wi["scene_prob"]

        truth_args = (fut, fm, cff, cfm, pair["agent_mask"])

        def terms(fac_scenes, fac_probs, cf_scenes, cf_probs, truth_args=truth_args):
            return pair_terms(fac_scenes, fac_probs, cf_scenes, cf_probs, *truth_args)

        metric = terms(sc[b, k_fac], pr[b, k_fac], sc[b, k_cf], pr[b, k_cf])
        reacting = metric["reacting"]
        # the gain of each reacting agent's predicted reaction along its true one
        known_steps = fm & cfm & pair["agent_mask"][..., None]
        r_true = np.where(known_steps[..., None], cff[..., :2] - fut[..., :2], 0.0)
        r_pred = np.where(known_steps[..., None], top_scene(sc[b, k_cf], pr[b, k_cf]), 0.0) - np.where(
            known_steps[..., None], top_scene(sc[b, k_fac], pr[b, k_fac]), 0.0
        )
        dot = (r_true * r_pred).sum((-1, -2))
        size2 = (r_true * r_true).sum((-1, -2))
        peak = np.linalg.norm(r_true, axis=-1).max(-1)
        gains.append(np.stack([dot[reacting] / size2[reacting], peak[reacting]], -1))
        s["n"] += reacting.sum()
        s["r0"] += metric["r0"][reacting].sum()
        pool("metric", metric, reacting)
        s["same_token"] += ((k_fac == k_cf)[:, None] & reacting).sum()

        # exact endpoints: factual first, then every goal of the sample
        fac_end = last_valid_position(arrays["future"][:, 0], arrays["future_mask"][:, 0])
        cf_end = np.stack(
            [last_valid_position(cf_all[:, j, 0], cfm_all[:, j, 0]) for j in range(valid.shape[1])], 1
        )
        intents = np.concatenate([fac_end[:, None], np.where(valid[..., None], cf_end, fac_end[:, None])], 1)
        wq = model.predict(batch, intents=torch.from_numpy(np.nan_to_num(intents).astype(np.float32))).numpy()
        pool(
            "exact endpoints",
            terms(
                wq["scenes"][b, 0], wq["scene_prob"][b, 0], wq["scenes"][b, 1 + k], wq["scene_prob"][b, 1 + k]
            ),
            reacting,
        )

        marg, mprob = wi["marginals"], wi["marginal_prob"]
        m_fac, m_cf = marg[b, k_fac], marg[b, k_cf]  # (P, N, M, T, 2)
        err = np.linalg.norm(m_fac - fut[:, :, None, :, :2], axis=-1)
        w = fm[:, :, None]
        wta = ((err * w).sum(-1) / np.maximum(w.sum(-1), 1)).argmin(-1)  # (P, N)

        def mode(x: np.ndarray, modes: np.ndarray) -> np.ndarray:
            return np.take_along_axis(x, modes[:, :, None, None, None], 2)[:, :, 0]

        pool("factual-WTA mode", terms(*one_scene(mode(m_fac, wta)), *one_scene(mode(m_cf, wta))), reacting)
        pf = mprob[b, k_fac][..., None, None]
        pool("mode-mean", terms(*one_scene((pf * m_fac).sum(2)), *one_scene((pf * m_cf).sum(2))), reacting)
        n_scene = sc.shape[2]
        best = np.full(reacting.shape, np.inf)
        for i in range(n_scene):
            for j in range(n_scene):
                t = terms(*one_scene(sc[b, k_fac][:, i]), *one_scene(sc[b, k_cf][:, j]))
                best = np.minimum(best, np.where(reacting, t["re"], np.inf))
        s["best scene pair|re"] += best[reacting].sum()

        known = (fm & cfm)[..., None]
        truth = np.where(known, cff[..., :2] - fut[..., :2], 0.0)
        truth[:, 0] = 0.0  # the ego's own change is the intervention
        for alpha in ALPHAS:
            t = terms(sc[b, k_fac], pr[b, k_fac], sc[b, k_fac] + alpha * truth[:, None], pr[b, k_fac])
            sel = np.isfinite(t["cf_ade_kcf"]) & t["pair_reacting"]
            s[f"a{alpha}|kcf"] += t["cf_ade_kcf"][sel].sum()
            s[f"a{alpha}|kfac"] += t["cf_ade_kfac"][sel].sum()
            pool(f"a{alpha}", t, t["reacting"])
            s[f"a{alpha}|r0"] += t["r0"][t["reacting"]].sum()
        sel = np.isfinite(metric["cf_ade_kcf"]) & metric["pair_reacting"]
        s["model|kcf"] += metric["cf_ade_kcf"][sel].sum()
        s["model|kfac"] += metric["cf_ade_kfac"][sel].sum()

    print(
        f"model {args.model}; data {args.data}; {int(s['n'])} reacting agents, RE0 {s['r0'] / s['n']:.3f} m"
    )
    print(f"  reacting agents whose k_cf is k_fac (no reaction predictable): {s['same_token'] / s['n']:.3f}")
    g = np.concatenate(gains)
    print(
        f"  gain of the predicted reaction along the true one (r_hat . r / |r|^2): median "
        f"{np.median(g[:, 0]):.2f}; < 0.1 (almost none): {(g[:, 0] < 0.1).mean():.2f}, "
        f"> 0.5: {(g[:, 0] > 0.5).mean():.2f}"
    )
    for lo, hi in ((0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, np.inf)):
        sel = (g[:, 1] >= lo) & (g[:, 1] < hi)
        if sel.any():
            median = np.median(g[sel, 0])
            print(f"    peak reaction {lo:g}-{hi:g} m: {int(sel.sum())} agents, median gain {median:.2f}")
    print("RE_ratio by readout:")
    for name in ("metric", "exact endpoints", "factual-WTA mode", "mode-mean", "best scene pair"):
        print(f"  {name:18s} {s[name + '|re'] / s['r0']:.3f}")
    print("cf_minADE_kcf / cf_minADE_kfac over reacting pairs:")
    model_ratio, model_re = s["model|kcf"] / s["model|kfac"], s["metric|re"] / s["r0"]
    print(f"  the model          {model_ratio:.3f}  (RE_ratio {model_re:.3f})")
    for alpha in ALPHAS:
        ratio = s[f"a{alpha}|kcf"] / s[f"a{alpha}|kfac"]
        re = s[f"a{alpha}|re"] / s[f"a{alpha}|r0"]
        print(f"  k_fac scenes + {alpha:.2f} x true reaction: {ratio:.3f}  (RE_ratio {re:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
