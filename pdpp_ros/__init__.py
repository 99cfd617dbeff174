"""pdpp_ros: ParkDiffusion++ joint multi-agent trajectory prediction for automated parking."""

__version__ = "0.1.0"
