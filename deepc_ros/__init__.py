"""deepc_ros: Data-enabled Predictive Control for the Menzi Muck M545 walking excavator."""

__version__ = "0.1.0"
