"""snowjax: a differentiable 2D discrete-element simulator of dense snow avalanches."""

__version__ = "0.1.0"
