"""Robot-agnostic parallel mechanisms: closed-form kinematics, Jacobians, singularities, MjSpec elements.

One module per mechanism of the paper's §III: :mod:`differential` (eq. 1), :mod:`five_bar`
(eqs. 2-4), :mod:`four_bar` (eqs. 5-8); :mod:`backlash` turns a deadband into MuJoCo's
constraint impedance (eq. 9); :mod:`planar` and :mod:`mjcf` hold what they share.
"""
