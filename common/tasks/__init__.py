"""Task files, ``common/tasks/<name>.toml``, each parsed once into its kPAM terms and ``[episode]`` table."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from common.tasks.episode_spec import EpisodeSpec, parse_episode
from common.tasks.kpam_spec import TaskSpec, parse_kpam
from common.tasks.toml_table import TomlTable, invalid

TASKS_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Task:
    kpam: TaskSpec  # the keypoints and terms of T_action's optimisation
    episode: EpisodeSpec | None  # how a pick-and-place of it runs and is scored (None: the file has no [episode])

    @property
    def name(self) -> str:
        return self.kpam.name


def task_names() -> list[str]:
    """The task files in TASKS_DIR, by name."""
    return sorted(p.stem for p in TASKS_DIR.glob("*.toml"))


def task_path(name: str) -> Path:
    """``common/tasks/<name>.toml``; INVALID_FIELD listing the known tasks when there is none."""
    path = TASKS_DIR / f"{name}.toml"
    if "/" in name or not path.is_file():
        raise invalid("task", f"no task {name!r}; known tasks are {task_names()} (or send the spec text)")
    return path


def parse_task(text: str, source: str = "spec") -> Task:
    """A task from TOML text; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise invalid(source, f"not valid TOML: {exc}") from None
    top = TomlTable(data, source)
    kpam = parse_kpam(top)
    episode = parse_episode(TomlTable(top.get("episode"), f"{source}.episode"), kpam) if "episode" in data else None
    top.done()
    return Task(kpam, episode)


@lru_cache(maxsize=32)
def load_task(name: str) -> Task:
    """The task ``common/tasks/<name>.toml``."""
    return parse_task(task_path(name).read_text(), name)
