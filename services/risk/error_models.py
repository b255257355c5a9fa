"""`kpam train error-model`: models of the deployed perception's keypoint errors (thesis 8.2.1–8.2.2).

The factorised pipeline evaluates planning and execution on keypoints drawn from
Q(z) = E_p(x,y)[p(z | x, y) 1(perception works)]: the true keypoints plus an error e (detected minus
true, [m] in W, all keypoints stacked) drawn from a model fitted to the (x, y, e) tuples of perception
successes (``services.risk.perception_errors``). Three models, in torch, all over e in cm:

- ``isotropic``: one 1-D Gaussian per coordinate (the thesis's three 1-D Gaussians, per keypoint);
- ``full``: one Gaussian with a full covariance over the whole error vector (keypoints correlate: a
  network that misplaces the mug misplaces all its keypoints together);
- ``conditional``: a mixture density network, p(e | c) a mixture of full-covariance Gaussians (as many
  as the val likelihood chooses among MIXTURE_CHOICES) whose weights, means and Cholesky factors an MLP
  computes from the condition c (the pose on the table, yaw as sin/cos, the shape embedding). The thesis used a conditional GAN; a density model is
  fitted by maximum likelihood, gives a held-out likelihood to compare with the Gaussians and to stop
  early on, and needs no adversarial balance on 2,000 tuples.

Samples are truncated to perception successes (every keypoint within PERCEPTION_TOL), as Q is (the models are
fitted to the successes untruncated: their tails are slightly narrow, so the failure rates slightly low).
The tuples are split by instance: FIT_SHARE of the instances fit, VAL_SHARE choose the stopping
epoch, the rest are held out for ``held_out_check`` (energy distance with a permutation test, the
energy distance of the fit set itself for scale, and the coverage of error quantiles).

    kpam train error-model --model conditional --data bench/results/risk/keypoint-errors-shelf-ID/evaluations.jsonl
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from services.risk.perception_errors import PERCEPTION_TOL, ErrorData, load_error_data
from services.risk.pipeline import pipeline_scenario

MODELS = ("isotropic", "full", "conditional")
WEIGHTS_DIR = Path(__file__).parent / "error_models"
CM = 100.0  # [cm/m] the models work in cm
FIT_SHARE, VAL_SHARE = 0.70, 0.15  # of the instances; the rest are held out
MIXTURE_CHOICES = (1, 2, 4)  # components of the conditional model, chosen by the val likelihood
HIDDEN = 64  # its MLP's width
EPOCHS, PATIENCE = 600, 40  # full-batch Adam steps at most; stop after PATIENCE without a better val likelihood
LEARNING_RATE, WEIGHT_DECAY = 1e-3, 1e-4
MIN_STD = 0.01  # [cm] floor of a component's scale
QUANTILES = (0.5, 0.9, 0.95, 0.99)
CHECK_SAMPLES = 200  # model samples per held-out condition for the quantile coverage
PERMUTATIONS = 200  # of the energy-distance test
MAX_RESAMPLE = 50  # rounds of truncation resampling before giving up


@dataclass(frozen=True)
class Conditioner:
    """c(x, y): the pose scaled to [0, 1] over the prior's box, each angle as (sin, cos), the shape embedding."""

    lo: np.ndarray  # the prior box of x
    hi: np.ndarray
    embedding: np.ndarray  # (|Y|, n_z)

    @classmethod
    def of(cls, scenario_name: str) -> Conditioner:
        task = scenario_name.split("/", 1)[1]
        sc = pipeline_scenario(task.removesuffix("-lying"), task.endswith("-lying"))
        return cls(sc.x_prior.low, sc.x_prior.high, sc.y_embedding)

    def __call__(self, xs: np.ndarray, ys: np.ndarray) -> torch.Tensor:
        planar = (xs[:, :2] - self.lo[:2]) / (self.hi[:2] - self.lo[:2])
        angles = xs[:, 2:]
        return torch.as_tensor(np.hstack([planar, np.sin(angles), np.cos(angles), self.embedding[ys]]), dtype=torch.float32)

    @property
    def dim(self) -> int:
        return 2 + 2 * (len(self.lo) - 2) + self.embedding.shape[1]


class IsotropicGaussian(nn.Module):
    """Independent 1-D Gaussians, one per coordinate of e [cm]; ignores the condition."""

    def __init__(self, dim: int):
        super().__init__()
        self.mean = nn.Parameter(torch.zeros(dim), requires_grad=False)
        self.log_std = nn.Parameter(torch.zeros(dim), requires_grad=False)

    def fit(self, e: torch.Tensor, c: torch.Tensor, e_val: torch.Tensor, c_val: torch.Tensor) -> dict:
        self.mean.copy_(e.mean(0))
        self.log_std.copy_(e.std(0).clamp_min(MIN_STD).log())
        return {}

    def distribution(self, c: torch.Tensor) -> torch.distributions.Distribution:
        normal = torch.distributions.Normal(self.mean.expand(len(c), -1), self.log_std.exp().expand(len(c), -1))
        return torch.distributions.Independent(normal, 1)


class FullGaussian(nn.Module):
    """One Gaussian with a full covariance over e [cm]; ignores the condition."""

    def __init__(self, dim: int):
        super().__init__()
        self.mean = nn.Parameter(torch.zeros(dim), requires_grad=False)
        self.scale_tril = nn.Parameter(torch.eye(dim), requires_grad=False)

    def fit(self, e: torch.Tensor, c: torch.Tensor, e_val: torch.Tensor, c_val: torch.Tensor) -> dict:
        self.mean.copy_(e.mean(0))
        cov = torch.cov(e.T) + MIN_STD ** 2 * torch.eye(e.shape[1])
        self.scale_tril.copy_(torch.linalg.cholesky(cov))
        return {}

    def distribution(self, c: torch.Tensor) -> torch.distributions.Distribution:
        return torch.distributions.MultivariateNormal(self.mean.expand(len(c), -1), scale_tril=self.scale_tril.expand(len(c), -1, -1))


class ConditionalMixture(nn.Module):
    """p(e | c): a mixture of ``mixtures`` full-covariance Gaussians over e [cm], its parameters an MLP of c."""

    def __init__(self, dim: int, condition_dim: int, mixtures: int):
        super().__init__()
        self.dim, self.mixtures = dim, mixtures
        self.n_tril = dim * (dim + 1) // 2
        self.net = nn.Sequential(nn.Linear(condition_dim, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN), nn.Tanh(),
                                 nn.Linear(HIDDEN, mixtures * (1 + dim + self.n_tril)))
        self.register_buffer("e_mean", torch.zeros(dim))
        self.register_buffer("e_std", torch.ones(dim))
        rows, cols = torch.tril_indices(dim, dim)
        self.register_buffer("rows", rows)
        self.register_buffer("cols", cols)

    def distribution(self, c: torch.Tensor) -> torch.distributions.Distribution:
        out = self.net(c).view(len(c), self.mixtures, -1)
        logits, means, tril_flat = out[..., 0], out[..., 1:1 + self.dim], out[..., 1 + self.dim:]
        tril = torch.zeros(len(c), self.mixtures, self.dim, self.dim)
        tril[..., self.rows, self.cols] = tril_flat
        diagonal = torch.nn.functional.softplus(torch.diagonal(tril, dim1=-2, dim2=-1)) + MIN_STD / self.e_std
        tril = torch.tril(tril, -1) + torch.diag_embed(diagonal)
        scale = torch.diag(self.e_std)  # the net works on standardised errors
        components = torch.distributions.MultivariateNormal(self.e_mean + means * self.e_std, scale_tril=scale @ tril)
        return torch.distributions.MixtureSameFamily(torch.distributions.Categorical(logits=logits), components)

    def fit(self, e: torch.Tensor, c: torch.Tensor, e_val: torch.Tensor, c_val: torch.Tensor) -> dict:
        self.e_mean.copy_(e.mean(0))
        self.e_std.copy_(e.std(0).clamp_min(MIN_STD))
        optimiser = torch.optim.Adam(self.net.parameters(), lr=LEARNING_RATE, weight_decay=WEIGHT_DECAY)
        best, best_epoch, best_state, history = float("inf"), 0, None, []
        for epoch in (bar := tqdm(range(EPOCHS), desc=f"conditional error model, {self.mixtures} components", unit="epoch",
                                   disable=None)):  # no bar off a terminal
            optimiser.zero_grad()
            loss = mean_nll(self, e, c)
            loss.backward()
            optimiser.step()
            with torch.no_grad():
                val = float(mean_nll(self, e_val, c_val))
            history.append({"epoch": epoch, "fit_nll": float(loss.detach()), "val_nll": val})
            bar.set_postfix(fit=f"{float(loss.detach()):.3f}", val=f"{val:.3f}")
            if val < best:
                best, best_epoch, best_state = val, epoch, {k: v.clone() for k, v in self.state_dict().items()}
            elif epoch - best_epoch >= PATIENCE:
                break
        self.load_state_dict(best_state)
        return {"best_epoch": best_epoch, "epochs_run": len(history), "history": history}


def mean_nll(module: nn.Module, e: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """The mean negative log-likelihood [nats] of errors e [cm] at conditions c."""
    return -module.distribution(c).log_prob(e).mean()


def make_model(name: str, dim: int, condition_dim: int, mixtures: int = 1) -> nn.Module:
    if name == "isotropic":
        return IsotropicGaussian(dim)
    if name == "full":
        return FullGaussian(dim)
    if name == "conditional":
        return ConditionalMixture(dim, condition_dim, mixtures)
    raise ValueError(f"error model {name!r}: one of {MODELS}")


@dataclass
class ErrorModel:
    """A fitted model with what it needs to draw keypoint offsets for a rollout."""

    name: str
    names: tuple[str, ...]  # keypoint order
    module: nn.Module
    conditioner: Conditioner
    scenario: str

    def sample(self, xs: np.ndarray, ys: np.ndarray, generator: torch.Generator) -> np.ndarray:
        """(n, K, 3) offsets [m], one per condition, truncated to perception successes."""
        c = self.conditioner(xs, ys)
        out = np.full((len(c), len(self.names), 3), np.nan)
        todo = np.arange(len(c))
        with torch.no_grad():
            for _ in range(MAX_RESAMPLE):
                dist = self.module.distribution(c[todo])
                e = _sample_seeded(dist, generator)
                e_m = e.numpy().reshape(len(todo), len(self.names), 3) / CM
                ok = np.linalg.norm(e_m, axis=2).max(axis=1) < PERCEPTION_TOL
                out[todo[ok]] = e_m[ok]
                todo = todo[~ok]
                if not len(todo):
                    return out
        raise RuntimeError(f"error model {self.name}: {len(todo)} conditions without a sample under {PERCEPTION_TOL} m")

    def offsets_W(self, x: np.ndarray, y: int, seed: int) -> dict[str, np.ndarray]:
        """One draw of the keypoints' offsets [m] at (x, y) from ``seed``."""
        draw = self.sample(x[None], np.array([y]), torch.Generator().manual_seed(int(seed) % 2**63))[0]
        return {k: draw[i] for i, k in enumerate(self.names)}

    def save(self, path: Path, metrics: dict) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"model": self.name, "names": list(self.names), "scenario": self.scenario,
                    "mixtures": getattr(self.module, "mixtures", 1), "state": self.module.state_dict()}, path)
        path.with_suffix(".json").write_text(json.dumps(metrics, indent=1) + "\n")


def _sample_seeded(dist: torch.distributions.Distribution, generator: torch.Generator) -> torch.Tensor:
    """A draw from ``dist`` with the global generator forked from ``generator`` (torch's distributions take none)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=generator)))
        return dist.sample()


def load_error_model(path: Path) -> ErrorModel:
    saved = torch.load(path, weights_only=True)
    conditioner = Conditioner.of(saved["scenario"])
    module = make_model(saved["model"], 3 * len(saved["names"]), conditioner.dim, saved["mixtures"])
    module.load_state_dict(saved["state"])
    return ErrorModel(saved["model"], tuple(saved["names"]), module.eval(), conditioner, saved["scenario"])


def split_by_instance(data: ErrorData, seed: int) -> tuple[ErrorData, ErrorData, ErrorData]:
    """(fit, val, held out): the instances present, shuffled by ``seed`` and cut FIT_SHARE / VAL_SHARE / rest."""
    instances = np.random.default_rng(seed).permutation(np.unique(data.ys))
    n_fit, n_val = round(FIT_SHARE * len(instances)), round(VAL_SHARE * len(instances))
    parts = instances[:n_fit], instances[n_fit:n_fit + n_val], instances[n_fit + n_val:]
    return tuple(data.subset(np.isin(data.ys, p)) for p in parts)


def energy_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The energy distance 2E|A-B| - E|A-A'| - E|B-B'| between two samples of vectors."""
    def mean_dist(u, v):
        return float(np.linalg.norm(u[:, None] - v[None], axis=2).mean())
    return 2 * mean_dist(a, b) - mean_dist(a, a) - mean_dist(b, b)


def energy_test(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """(energy distance, p-value) of paired samples a[i], b[i] (one observed error and one model draw at the same
    condition): under the model both members of a pair have the same law, so the permutations swap within pairs."""
    observed = energy_distance(a, b)
    beyond = 0
    for _ in range(PERMUTATIONS):
        swap = rng.random(len(a)) < 0.5
        beyond += energy_distance(np.where(swap[:, None], b, a), np.where(swap[:, None], a, b)) >= observed
    return observed, (beyond + 1) / (PERMUTATIONS + 1)


def held_out_check(model: ErrorModel, fit: ErrorData, held: ErrorData, seed: int) -> dict:
    """How well the model matches errors it was not fitted on: the held-out likelihood [nats per tuple, e in cm],
    the energy distance [cm] of held-out errors to model draws at the same conditions (with its paired
    permutation p-value; and of as many fit tuples to the held-out ones, for scale: the statistic's size depends
    on the sample sizes), and per quantile q the coverage: the fraction of
    held-out tuples whose worst keypoint error and whose error per keypoint lie under the model's q-quantile at their
    condition (calibrated: about q)."""
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    e_held = held.offsets.reshape(len(held.ys), -1) * CM
    with torch.no_grad():
        nll = float(mean_nll(model.module, torch.as_tensor(e_held, dtype=torch.float32), model.conditioner(held.xs, held.ys)))
    drawn = model.sample(held.xs, held.ys, generator).reshape(len(held.ys), -1) * CM
    energy, p_value = energy_test(e_held, drawn, rng)
    repeats = model.sample(np.repeat(held.xs, CHECK_SAMPLES, axis=0), np.repeat(held.ys, CHECK_SAMPLES), generator)
    repeats = repeats.reshape(len(held.ys), CHECK_SAMPLES, len(model.names), 3)
    observed_norm = np.linalg.norm(held.offsets, axis=2)  # (n, K) [m]
    model_norm = np.linalg.norm(repeats, axis=3)  # (n, S, K)
    coverage = {}
    for q in QUANTILES:
        per_keypoint = observed_norm <= np.quantile(model_norm, q, axis=1)
        worst = observed_norm.max(1) <= np.quantile(model_norm.max(2), q, axis=1)
        coverage[str(q)] = {"worst": round(float(worst.mean()), 4),
                            **{k: round(float(per_keypoint[:, i].mean()), 4) for i, k in enumerate(model.names)}}
    fit_e = fit.offsets.reshape(len(fit.ys), -1)[rng.choice(len(fit.ys), len(held.ys), replace=False)] * CM  # as many
    return {"held_out_tuples": len(held.ys), "held_out_instances": int(len(np.unique(held.ys))),
            "nll_nats": round(nll, 4), "energy_distance_cm": round(energy, 5), "energy_p_value": round(p_value, 4),
            "energy_distance_fit_vs_held_out_cm": round(energy_distance(fit_e, e_held), 5), "coverage": coverage}


def fit_model(name: str, data: ErrorData, scenario: str, seed: int) -> tuple[ErrorModel, dict]:
    """Fit one model on the perception successes of ``data``; its fit statistics and held-out check."""
    torch.manual_seed(seed)
    works = data.subset(data.works)
    fit, val, held = split_by_instance(works, seed)
    conditioner = Conditioner.of(scenario)

    def tensors(d: ErrorData):
        return torch.as_tensor(d.offsets.reshape(len(d.ys), -1) * CM, dtype=torch.float32), conditioner(d.xs, d.ys)

    fit_t, val_t = tensors(fit), tensors(val)
    candidates = []
    for mixtures in MIXTURE_CHOICES if name == "conditional" else (1,):
        module = make_model(name, 3 * len(data.names), conditioner.dim, mixtures)
        training = module.fit(*fit_t, *val_t)
        with torch.no_grad():
            candidates.append((float(mean_nll(module, *val_t)), mixtures, module, training))
    best_nll, mixtures, module, training = min(candidates, key=lambda t: t[0])
    if name == "conditional":
        training = {**training, "mixtures": mixtures, "val_nll_by_mixtures": {m: round(v, 4) for v, m, _, _ in candidates}}
    model = ErrorModel(name, data.names, module.eval(), conditioner, scenario)
    metrics = {"model": name, "seed": seed, "scenario": scenario, "keypoints": list(data.names),
               "tuples": {"all": len(data.ys), "perception_successes": len(works.ys), "fit": len(fit.ys), "val": len(val.ys),
                          "held_out": len(held.ys)},
               "val_nll_nats": round(best_nll, 4), "training": training,
               "held_out": held_out_check(model, fit, held, seed)}
    return model, metrics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kpam train error-model", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=[*MODELS, "all"], default="all", help="which model to fit (default all three)")
    p.add_argument("--data", type=Path, required=True, help="evaluations.jsonl of a perception/<task> campaign (kpam risk report)")
    p.add_argument("--scenario", default="pipeline/mug_on_shelf", help="the pipeline scenario whose X and Y the condition uses")
    p.add_argument("--out", type=Path, default=WEIGHTS_DIR, help=f"folder of <model>.pt and <model>.json (default {WEIGHTS_DIR})")
    p.add_argument("--seed", type=int, default=0, help="the instance split, initialisation and checks (default 0)")
    args = p.parse_args(argv)
    data = load_error_data(args.data)
    for name in MODELS if args.model == "all" else (args.model,):
        model, metrics = fit_model(name, data, args.scenario, args.seed)
        metrics["command"] = "kpam train error-model " + shlex.join(sys.argv[1:] if argv is None else argv)
        metrics["data"] = str(args.data)
        model.save(args.out / f"{name}.pt", metrics)
        held = metrics["held_out"]
        coverage = ", ".join(f"{q}: {v['worst']:.3f}" for q, v in held["coverage"].items())
        print(f"{name}: held-out NLL {held['nll_nats']:.3f} nats, energy {held['energy_distance_cm']:.4f} cm "
              f"(p {held['energy_p_value']:.3f}; fit vs held out {held['energy_distance_fit_vs_held_out_cm']:.4f}), "
              f"worst-error coverage {coverage} -> {args.out / (name + '.pt')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
