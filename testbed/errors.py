"""Exceptions shared by every layer.

Defined here (and re-exported by :mod:`testbed.io`) so that :mod:`testbed.units` can raise
the same error as the file reader without importing the I/O layer.
"""


class FlightDataError(ValueError):
    """A flight-data file or dataset does not follow the contract.

    The message names the source (file path or ``"<dataset>"``), the variable or
    attribute at fault and what was expected, so a user can fix the file without
    reading the code.
    """
