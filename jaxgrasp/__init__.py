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
"""

__version__ = "0.1.0"
