"""mbq: find out where bits matter when a planning world model is quantized."""

__version__ = "0.1.0"
