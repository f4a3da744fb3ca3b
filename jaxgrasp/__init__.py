"""jaxgrasp: batched, certified contact-force optimisation for picking fragile spherical fruit.

Modules, one per stage of the pipeline: :mod:`~jaxgrasp.kinematics` (screws, POE,
Jacobians), :mod:`~jaxgrasp.hand` (hand descriptions, IK), :mod:`~jaxgrasp.contact`,
:mod:`~jaxgrasp.grasp` (grasp matrix, exact equilibrium), :mod:`~jaxgrasp.objectives`,
:mod:`~jaxgrasp.quality`, :mod:`~jaxgrasp.problem`, the solvers
:mod:`~jaxgrasp.nsga2` and :mod:`~jaxgrasp.ade`, :mod:`~jaxgrasp.certificate`, and the
orchestrator :mod:`~jaxgrasp.solve`.
"""

__version__ = "0.1.0"
