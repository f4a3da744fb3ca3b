"""jaxgrasp: batched, certified contact-force optimisation for picking fragile spherical fruit.

The package is layered as the pipeline runs:

* :mod:`jaxgrasp.model`: the physics and the problem — POE kinematics, hands, contacts, the grasp
  matrix and exact equilibrium, objectives, grasp quality, and the batched problem
  (:mod:`~jaxgrasp.model.problem`);
* :mod:`jaxgrasp.solvers`: NSGA-II and adaptive DE behind one contract
  (:mod:`~jaxgrasp.solvers.base`), the GPU selection kernel, the interior-point polish, the convex
  certificate and robust plans;
* :mod:`jaxgrasp.pipeline`: config, the ``solve`` orchestrator, sweeps over devices and processes,
  the writing of outputs and the hand's force tables;
* :mod:`jaxgrasp.sim`: MuJoCo MJX validation (fingertips or the hand) and simulated field trials;
* :mod:`jaxgrasp.plots` and :mod:`jaxgrasp.cli`.

The flat module names (``jaxgrasp.solve``, ``jaxgrasp.nsga2``, …) stay importable as aliases of
their modules in the layers.
"""

import importlib
import importlib.abc
import importlib.util
import sys

__version__ = "0.1.0"

_LAYER = {
    "kinematics": "model", "contact": "model", "grasp": "model", "hand": "model", "objectives": "model",
    "quality": "model", "problem": "model",
    "nsga2": "solvers", "ade": "solvers", "selection_kernel": "solvers", "refine": "solvers",
    "certificate": "solvers", "robust": "solvers",
    "config": "pipeline", "solve": "pipeline", "sweep": "pipeline", "distributed": "pipeline",
    "export": "pipeline", "outputs": "pipeline",
    "validate": "sim", "validate_hand": "sim", "trial": "sim", "hand_mjcf": "sim",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``jaxgrasp.<name>`` → the same module object as ``jaxgrasp.<layer>.<name>`` (imported on first use)."""

    def find_spec(self, fullname, path=None, target=None):
        pkg, _, name = fullname.rpartition(".")
        if pkg == __name__ and name in _LAYER:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        name = spec.name.rpartition(".")[2]
        return importlib.import_module(f"{__name__}.{_LAYER[name]}.{name}")

    def exec_module(self, module):
        pass


if not any(isinstance(f, _Alias) for f in sys.meta_path):
    sys.meta_path.append(_Alias())


def __getattr__(name):
    if name in _LAYER:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
