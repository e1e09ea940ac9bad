"""Dataset format v1: a directory of CSV files (see README, "Data and model formats").

| file           | columns / content                                                          |
|----------------|----------------------------------------------------------------------------|
| dataset.json   | {"format": "intentd-dataset", "version": 1, "name", "units": "m"} (+ description, source) |
| goals.csv      | goal_set,goal,x,y,z                                                        |
| episodes.csv   | episode,goal_set,goal,subject,split                                        |
| hand.csv       | episode,t,x,y,z   (t in seconds, strictly increasing within an episode)    |
| gaze.csv       | episode,t,x,y,z   (optional; empty or NaN coordinates = invalid sample)    |

Ids are strings; extra columns are ignored. The reader reports every problem with file,
line and column and never guesses; the writer round-trips exactly (floats are written with
`repr`, the shortest string that reads back to the same double).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT = "intentd-dataset"
VERSION = 1
SPLITS = ("train", "valid", "test", "")


@dataclass(frozen=True)
class GoalSet:
    """Candidate goals of one scene: ids in file order and their positions (G, 3) in metres."""

    name: str
    ids: tuple[str, ...]
    positions: np.ndarray

    def index(self, goal_id: str) -> int:
        return self.ids.index(goal_id)


@dataclass
class Episode:
    """One reach from movement onset to its end, with its true goal."""

    episode: str
    goal_set: str
    goal: str
    t: np.ndarray  # (T,) seconds, strictly increasing
    hand: np.ndarray  # (T, 3) metres
    subject: str = ""
    split: str = ""
    gaze_t: np.ndarray | None = None  # (Tg,) seconds
    gaze: np.ndarray | None = None  # (Tg, 3) metres; rows of NaN are invalid samples

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


@dataclass
class Dataset:
    name: str
    goal_sets: dict[str, GoalSet]
    episodes: list[Episode]
    description: str = ""
    source: str = ""
    units: str = "m"
    extra: dict = field(default_factory=dict)  # other keys of dataset.json, kept on round trip

    def split(self, *names: str) -> list[Episode]:
        """Episodes whose split is one of `names` ("all" selects every episode)."""
        if "all" in names:
            return list(self.episodes)
        return [e for e in self.episodes if e.split in names]

    def goals_of(self, episode: Episode) -> GoalSet:
        return self.goal_sets[episode.goal_set]
