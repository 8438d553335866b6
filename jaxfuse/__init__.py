"""jaxfuse: end-to-end learned GNSS/IMU/chassis fusion for vehicle localization.

Modules, in import order: ``schema`` (data), ``physics`` (equations), ``nets`` (networks),
``filter`` (the recurrence), ``losses``; then ``baselines``, ``sim``, ``io``, and the entry
points ``training`` and ``evaluate``.
"""

__version__ = "0.1.0"
