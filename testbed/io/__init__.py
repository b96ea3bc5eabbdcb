"""Flight-data I/O: the file contract (``../shared/spec/flight-data.md``).

Import from here: ``from testbed.io import read_flight_data, write_flight_data,
validate_flight_data, convert_to_si, time_seconds, VARIABLES, VariableSpec, FlightDataError``.
"""

from testbed.errors import FlightDataError
from testbed.io.flightdata import (
    CONVERTED_ATTRS,
    KINDS,
    VARIABLES,
    VariableSpec,
    convert_to_si,
    read_flight_data,
    record_summary,
    summaries_match,
    time_seconds,
    validate_flight_data,
    variable_spec,
    write_flight_data,
    write_netcdf_atomic,
)

__all__ = [
    "FlightDataError",
    "VariableSpec",
    "VARIABLES",
    "KINDS",
    "CONVERTED_ATTRS",
    "variable_spec",
    "read_flight_data",
    "write_flight_data",
    "write_netcdf_atomic",
    "validate_flight_data",
    "convert_to_si",
    "time_seconds",
    "record_summary",
    "summaries_match",
]
