"""Episodes as files and figures: trajectory CSVs, metrics files, plots, benchmarks."""

from .files import read_voltages_csv, write_episode, write_metrics
from .plots import plot_episode, plot_evaluation, plot_friction_sweep, plot_front, plot_horizon, plot_pareto

__all__ = [
    "plot_episode",
    "plot_evaluation",
    "plot_friction_sweep",
    "plot_front",
    "plot_horizon",
    "plot_pareto",
    "read_voltages_csv",
    "write_episode",
    "write_metrics",
]
