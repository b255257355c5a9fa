"""How much of the texture risk (`textures/mug/detected`) the texture decides: a grid of prior draws of x by
textures y, every cell evaluated once (sensor noise from a per-cell seed). Reports the two-way variance shares
(x's main effect, y's, the rest: interaction and sensor noise) and, at high quantiles of the risk, whether a
failing texture's latent neighbours (the kNN graph's, k = 5) fail at the same x more often than any texture does:
the gain that the graph proposal of splitting and the graph search live on (thesis 8.1.3).

    python -m bench.texture_y_share --xs 30 --textures 100                 # ~2.5 min on one core
    python -m bench.texture_y_share --xs 20 --textures 100 --upright --width 0.2
"""

from __future__ import annotations

import argparse

import numpy as np
from sklearn.neighbors import NearestNeighbors

from bench.report import write

NEIGHBOURS = 5
QUANTILES = (0.9, 0.97, 0.99)


def risk_grid(n_x: int, n_y: int, upright: bool, width: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_x, n_y) risks [cm] and the textures' indices; x drawn from the prior, upright only and shrunk to ``width``
    of the box about its centre if asked."""
    import torch
    from tqdm import tqdm

    from services.risk.textures import texture_set
    from services.risk.textures.scenario import LYING_FRACTION, X_NAMES, TextureRisk, x_prior

    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    prior = x_prior()
    centre = (prior.low + prior.high) / 2
    xs = centre + width * (prior.sample(rng, n_x) - centre)
    if upright:
        xs[:, X_NAMES.index("lying")] = rng.uniform(LYING_FRACTION, 1.0, n_x)
    ys = rng.choice(texture_set.N_TEXTURES, n_y, replace=False)
    risk = TextureRisk(no_detection_risk=0.0)  # `textures/mug/detected`
    seeds = rng.integers(0, 2**62, (n_x, n_y)).astype(np.uint64)
    return np.stack([risk(np.repeat(x[None], n_y, 0), ys, s) for x, s in tqdm(zip(xs, seeds), total=n_x, desc="x draws")]), ys


def neighbour_rates(R: np.ndarray, neighbours: np.ndarray, q: float) -> tuple[float, float]:
    """At the q-quantile threshold: P(a latent neighbour fails | the texture fails, same x) and P(a texture fails | same
    x), both averaged over the failing cells."""
    F = R >= np.quantile(R, q)
    cells = [(a, j) for a in range(len(F)) for j in np.flatnonzero(F[a])]
    return float(np.mean([F[a, neighbours[j]].mean() for a, j in cells])), float(np.mean([F[a].mean() for a, _ in cells]))


def main(n_x: int, n_y: int, upright: bool, width: float, seed: int) -> None:
    from services.risk.textures import texture_set

    R, ys = risk_grid(n_x, n_y, upright, width, seed)
    total, x_main, y_main = R.var(), R.mean(axis=1).var(), R.mean(axis=0).var()
    _, idx = NearestNeighbors(n_neighbors=NEIGHBOURS + 1).fit(texture_set.embedding()[ys]).kneighbors(texture_set.embedding()[ys])
    rows = []
    for q in QUANTILES:
        near, any_ = neighbour_rates(R, idx[:, 1:], q)
        F = R >= np.quantile(R, q)
        rows.append(f"| {q:g} | {np.quantile(R, q):.2f} | {near:.3f} | {any_:.3f} | {F.any(axis=0).mean():.2f} | {F.any(axis=1).mean():.2f} |")
    prior = f"{'upright, ' if upright else ''}{'the whole box' if width == 1 else f'{width:g} of the box about its centre'}"
    body = (f"{n_x} prior draws of x ({prior}) × {n_y} textures, seed {seed}; mean risk {R.mean():.2f} cm.\n\n"
            f"Variance shares: x's main effect **{x_main / total:.2f}**, the texture's **{y_main / total:.2f}**, "
            f"interaction and sensor noise {(total - x_main - y_main) / total:.2f}.\n\n"
            f"| quantile | threshold [cm] | P(a neighbour fails \\| fails, same x) | P(any texture fails \\| same x) | "
            f"textures that fail somewhere | x that fail with some texture |\n|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    tag = f"{'upright-' if upright else ''}w{width:g}"
    write(f"texture_y_share_{tag}", "Texture risk: how much the texture decides", body)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--xs", type=int, default=30, help="prior draws of x")
    parser.add_argument("--textures", type=int, default=100, help="textures, drawn without replacement")
    parser.add_argument("--upright", action="store_true", help="upright mugs only")
    parser.add_argument("--width", type=float, default=1.0, help="the x box shrunk to this fraction about its centre")
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    main(args.xs, args.textures, args.upright, args.width, args.seed)
