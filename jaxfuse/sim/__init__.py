"""The embedded simulator: routes, sensors, GNSS environments and datasets (numpy only).

Every effect and default value is documented in one place, :mod:`jaxfuse.sim.config`.
"""
