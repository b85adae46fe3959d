"""deploy: frozen estimator artifacts, the numpy flight runtime, failsafes, logs and ``fly.py``.

Data flow on the companion computer::

    camera -> vo (MonocularVO, via deploy.vo_adapter) -> deploy.runtime (diffscale.law under numpy)
           -> deploy.safety (failsafes, clamps) -> deploy.vehicles (sim | mavlink) ; deploy.log every tick

Nothing here imports JAX; MuJoCo is imported only by the software-in-the-loop vehicle
(``deploy.vehicles.sim`` and the loopback autopilot), never by ``deploy.runtime``.
"""
