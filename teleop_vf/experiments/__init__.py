"""The paper's experiments and the benchmarks, in pure numerics: test data (the bunny scan,
synthetic camera views), agents along a flow, the Euclidean baseline, the authors' reference
stack, run metrics, figures and reports, and the accuracy benchmark on noisy views.

Imports every pure layer (:mod:`teleop_vf.field`, :mod:`teleop_vf.control`,
:mod:`teleop_vf.link`) and the foundation modules — never pydrake.
"""
