"""diffscale: stability-based metric scale estimation for monocular VO on a quadrotor.

Importing the package imports nothing heavy: ``diffscale.theory``, ``diffscale.law`` and
``diffscale.config`` run on numpy alone (the drone's runtime uses them); the study modules
(``rollout``, ``sensing``, ``scenarios``, ``surrogate``, ``tune``) need JAX and MuJoCo-MJX.
"""
__version__ = "0.1.0"
