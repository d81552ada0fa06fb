"""Learned controllers: the oracle dataset (Minari), offline IQL and online TD3 (d3rlpy),
the exported policy (weights as data; TorchScript, ONNX and C exports) and its controller for the harness.

``collect`` → ``offline`` (IQL) → ``online`` (TD3) → ``export`` (with ``cexport``, the C
function) → ``policy``; ``bench`` times an exported policy; ``finetune`` holds the
fine-tuning remedies as arms of one comparison (``grasp train compare``); ``scaling``
measures held-out quality against the episodes and updates IQL gets; ``residual`` is the
bounded correction on the LQR/PID running on the estimator (its env, its controller
``residual:PATH``) and ``residual_train`` trains it online (SB3 TD3). Every online stage is
one loop, ``trainer``, with the libraries as ``backends`` (``d3rlpy``, ``sb3``). ``datasets``
checks dataset ids, records and locks collections and loads datasets with their identity; ``runs`` saves
and loads trained runs (learner files without pickles, ``run.json`` records,
:func:`runs.load_run`).
"""


def _import_gym_quietly() -> None:
    """d3rlpy imports gym 0.26 (unused here: the env is Gymnasium's), which prints a four-line
    deprecation banner on stderr when first imported; a command's answer on stderr is one line, so
    gym is imported here once with its banner held back (about 50 ms)."""
    import contextlib
    import importlib
    import io

    with contextlib.redirect_stderr(io.StringIO()), contextlib.suppress(ImportError):
        importlib.import_module("gym")


_import_gym_quietly()
