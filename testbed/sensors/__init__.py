"""Sensor models: measurement records from truth (``testbed sense``).

* :mod:`testbed.sensors.models` -- pure, vectorized error models.
* :mod:`testbed.sensors.suite` -- :class:`ChannelSpec`, :class:`SensorSuite`, TOML loading,
  the paper's presets (``presets/example1.toml`` ... ``example5.toml``).
* :mod:`testbed.sensors.sense` -- :func:`sense` and the ``sense`` CLI verb.
"""

from testbed.sensors.sense import sense
from testbed.sensors.suite import (
    PRESETS,
    ChannelSpec,
    RadarSite,
    SensorConfigError,
    SensorSuite,
    load_suite,
    parse_suite,
)

__all__ = ["sense", "PRESETS", "ChannelSpec", "RadarSite", "SensorConfigError", "SensorSuite",
           "load_suite", "parse_suite"]
