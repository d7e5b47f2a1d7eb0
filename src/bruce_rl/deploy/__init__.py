"""Deployment of a trained policy (paper §IV-B, §V-B): ONNX export, the 50 Hz runtime and a simulated robot.

* ``export``: policy folder (Brax parameters + normaliser, JAX) -> one ONNX file with its metadata;
* ``policy``: the ONNX file at run time: onnxruntime or a pure-numpy forward pass, and the metadata;
* ``env/madgwick.py`` (shared with the MPC's state estimator): orientation from gyro +
  accelerometer, for the projected gravity;
* ``runtime``: raw sensor readings -> observation -> policy -> motor targets, at 50 Hz;
* ``robot``: the ``RobotInterface`` boundary and MuJoCo C behind it (sim-as-hardware);
* ``bench``: per-inference latency.

Only ``export`` imports JAX; the runtime path uses onnxruntime and numpy.
"""
