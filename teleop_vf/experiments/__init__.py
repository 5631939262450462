"""The paper's experiments and the benchmarks, in pure numerics: test data (the bunny scan,
synthetic camera views), agents along a flow, the Euclidean baseline, the authors' reference
stack, run metrics, figures and reports, the accuracy benchmark on noisy views, and the stress
harness (:mod:`.stress`: the station driven as a process over zenoh by random and adversarial
operators, its promises judged).

Imports every pure layer (:mod:`teleop_vf.field`, :mod:`teleop_vf.control`,
:mod:`teleop_vf.link`) and the foundation modules — never pydrake.
"""
