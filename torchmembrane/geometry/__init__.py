"""Geometry of box-spline membranes: spline, quadrature, basis and surface quantities."""
