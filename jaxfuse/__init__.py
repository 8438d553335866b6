"""jaxfuse: end-to-end learned GNSS/IMU/chassis fusion for vehicle localization.

Modules, in import order: ``schema`` (data), ``physics`` (equations), ``nets`` (networks),
``filter`` (the recurrence), ``losses``, ``batching`` (the data order); then ``baselines``,
``sim``, ``io``, and the entry points ``training`` and ``evaluate``, whose commands share
``cli``'s flags.
"""

__version__ = "0.1.0"
