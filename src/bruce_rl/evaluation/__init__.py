"""Sim-to-sim evaluation suite of a policy (or of the model-based baseline): the paper's §V
experiments run in simulation, their numbers, plots, videos and an HTML report.

Modules: ``surfaces`` (contact parameter sets), ``scenarios`` (typed scenario configs and the
jobs they expand to), ``metrics`` (fall, steps, gait frequency, recovery time... on plain arrays),
``rollout`` (batched runs through ``LocomotionEnv`` in MuJoCo C or MJX; the MPC loop),
``suite`` (``run_suite``: writes results.json / results.md / CSV / PNG / MP4), ``figures``,
``report`` (one self-contained HTML page), ``cli`` (``bruce-rl eval`` / ``bruce-rl report``).
"""
