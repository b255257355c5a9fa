"""A campaign's configuration: a TOML file parsed once into typed classes, with clear errors.

    scenario = "analytic/four-branch"   # a name in services/risk/scenarios.py
    algorithm = "splitting"             # splitting | naive | search
    seed = 7
    budget = 20000                      # risk evaluations at most
    workers = 2                         # risk workers the campaign waits for (or spawns)
    services = "own"                    # where spawned workers run pipeline rollouts (services/risk/rollout_stack.py)
    batch_size = 50                     # evaluations per request to one worker

    threshold = 12.5                    # optional: failure is r >= this (default: the scenario's)
    [splitting]                         # optional; the defaults of SplittingConfig
    samples_per_level = 1000
    level_probability = 0.1
    y_proposal = "graph"                # graph (kNN over the scenario's embedding, k of [search]) | uniform
    graph_uniform_weight = 0.05         # of the graph proposal's moves that jump uniformly over Y (exact
                                        # Hastings ratio): keeps the chains irreducible on a disconnected graph

    [naive]                             # n_samples = budget
    interval = "wilson"                 # wilson | exact (Clopper-Pearson)
    stop_failures = 100                 # optional: stop early at this many failures,
    stop_half_width = 0.2               # or at this half-width of the interval relative to the estimate,
    check_every = 200                   # checked after every this many evaluations

    [search]                            # its inner splitting takes [splitting]
    vertex_risk = "max"                 # max | mean
    expansion = "graph"                 # graph | random
    k = 10                              # kNN graph degree
"""

from __future__ import annotations

import dataclasses
import enum
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from services.risk.naive import BinomialInterval
from services.risk.search import Expansion, VertexRisk


class YProposalKind(str, enum.Enum):
    GRAPH = "graph"
    UNIFORM = "uniform"


class Algorithm(str, enum.Enum):
    SPLITTING = "splitting"
    NAIVE = "naive"
    SEARCH = "search"


class ConfigError(ValueError):
    """A campaign configuration that cannot run; the message names the field and the fix."""


@dataclass(frozen=True)
class SplittingSection:
    samples_per_level: int = 1000
    level_probability: float = 0.1
    mcmc_steps_per_sample: int = 1
    y_move_probability: float = 0.5
    max_levels: int = 30
    y_proposal: YProposalKind = YProposalKind.GRAPH
    graph_uniform_weight: float = 0.05


@dataclass(frozen=True)
class NaiveSection:
    interval: BinomialInterval = BinomialInterval.WILSON
    stop_failures: int = 0  # 0: run the whole budget
    stop_half_width: float = 0.0  # relative to the estimate; 0: never
    check_every: int = 200  # evaluations between the stopping checks (the algorithm's batch when a rule is set)

    @property
    def stops_early(self) -> bool:
        return bool(self.stop_failures or self.stop_half_width)


@dataclass(frozen=True)
class SearchSection:
    vertex_risk: VertexRisk = VertexRisk.MAX
    expansion: Expansion = Expansion.GRAPH
    exploration_probability: float = 0.2
    k: int = 10
    samples_per_level: int = 100  # of each y's inner splitting


@dataclass(frozen=True)
class CampaignConfig:
    scenario: str
    algorithm: Algorithm
    seed: int
    budget: int
    workers: int = 1
    batch_size: int = 50
    services: str = "local"  # spawned workers' --services
    threshold: float = float("nan")  # NaN: the scenario's
    splitting: SplittingSection = field(default_factory=SplittingSection)
    naive: NaiveSection = field(default_factory=NaiveSection)
    search: SearchSection = field(default_factory=SearchSection)


_SECTIONS = {"splitting": SplittingSection, "naive": NaiveSection, "search": SearchSection}


def parse_config(text: str, source: str = "config") -> CampaignConfig:
    """Parse TOML text; every problem is a ConfigError naming the field."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    top = {f.name: f for f in dataclasses.fields(CampaignConfig)}
    unknown = set(raw) - set(top)
    if unknown:
        raise ConfigError(f"{source}: unknown keys {sorted(unknown)}; known: {sorted(top)}")
    for name in ("scenario", "algorithm", "seed", "budget"):
        if name not in raw:
            raise ConfigError(f"{source}: missing required key {name!r}")
    values = {}
    for name, value in raw.items():
        if name in _SECTIONS:
            values[name] = _section(_SECTIONS[name], value, f"{source} [{name}]")
        else:
            values[name] = _value(top[name].type, value, f"{source}: {name}")
    config = CampaignConfig(**values)
    for name in ("budget", "workers", "batch_size"):
        if getattr(config, name) < 1:
            raise ConfigError(f"{source}: {name} must be at least 1, got {getattr(config, name)}")
    if not 0 <= config.seed < 2**63:
        raise ConfigError(f"{source}: seed must be in [0, 2**63), got {config.seed}")
    from services.risk.rollout_stack import parse_services
    from services.risk.scenarios import make_scenario

    try:
        parse_services(config.services, "w0")
    except ValueError as exc:
        raise ConfigError(f"{source}: services: {exc}") from None

    try:
        make_scenario(config.scenario)
    except ValueError as exc:
        raise ConfigError(f"{source}: scenario: {exc}") from None
    return config


def load_config(path: Path) -> CampaignConfig:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read campaign config {path}: {exc}") from None
    return parse_config(text, str(path))


def _section(cls, raw, where: str):
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a table, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(raw) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(fields)}")
    return cls(**{k: _value(fields[k].type, v, f"{where} {k}") for k, v in raw.items()})


def _value(type_name: str, value, where: str):
    """Convert one TOML value to the field's declared type (annotations are strings here)."""
    kinds = {"int": int, "float": float, "str": str, "Algorithm": Algorithm, "BinomialInterval": BinomialInterval,
             "VertexRisk": VertexRisk, "Expansion": Expansion, "YProposalKind": YProposalKind}
    kind = kinds[type_name]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if issubclass(kind, enum.Enum):
        try:
            return kind(value)
        except ValueError:
            raise ConfigError(f"{where}: {value!r} is not one of {[e.value for e in kind]}") from None
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ConfigError(f"{where}: expected {kind.__name__}, got {value!r}")
    return value
