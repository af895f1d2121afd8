"""stagehil: data-driven multi-axis resonant filter design for high-precision scan stages.

The subpackages form the pure domain library (arrays in, arrays out); ``services.*.service``
modules wrap it with Zenoh I/O and ``api/`` with HTTP.
"""
