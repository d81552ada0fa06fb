"""Episodes as data: running a voltage sequence on the twin, trajectory CSVs, metrics files, plots."""

from .episode import Episode, run_open_loop
from .files import read_voltages_csv, write_episode
from .plots import plot_episode

__all__ = ["Episode", "run_open_loop", "read_voltages_csv", "write_episode", "plot_episode"]
