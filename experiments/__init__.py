"""Experiments on top of the library (installed as ``spmt_rl.experiments``).

* :mod:`~spmt_rl.experiments.presets`: named experiment configurations (env, agent settings, trials).
* :mod:`~spmt_rl.experiments.runs`: training and evaluating a preset in a run directory (resumable).
* :mod:`~spmt_rl.experiments.protocols`: the one registry of test protocols, keyed by env id.
* :mod:`~spmt_rl.experiments.cartpole`: the paper's cart-pole test protocol (Figures 3 and 4).
* :mod:`~spmt_rl.experiments.arm`: the block-stacking test protocol (Figure 6).
* :mod:`~spmt_rl.experiments.generic`: the goal-conditioned protocol of every other env.
* :mod:`~spmt_rl.experiments.figures`, :mod:`~spmt_rl.experiments.report`, :mod:`~spmt_rl.experiments.results`:
  figures, the table beside the paper's numbers, and the one ``results.json`` writer.
* :mod:`~spmt_rl.experiments.cli`: the ``spmt-rl`` command.
"""
