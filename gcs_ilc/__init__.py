"""gcs-ilc: iterative learning control of a repetitive heading manoeuvre over MAVLink."""

__version__ = "0.1.0"
