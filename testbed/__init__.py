"""testbed: a JSBSim-driven simulation-and-estimation testbed for aircraft flight-data analysis.

Layers (each imports only the ones below it):

* ``frames``, ``units``, ``atmosphere`` -- pure geometry and conversions.
* ``io`` -- the flight-data file contract (read, validate, write atomically).
* ``sim`` -- JSBSim truth generation (the only place with JSBSim properties, feet, knots).
* ``sensors`` -- measurement records from truth.
* ``estimation`` -- the SMACK smoother and the EKF-RTS alternative.
* ``report``, ``study``, ``pipeline`` -- reports, sweeps and the main job.
* ``cli`` -- the ``testbed`` command.
"""

__version__ = "0.1.0"
