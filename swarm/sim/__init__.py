"""The embedded plant (unicycles, sensing, switching graphs) and the in-process simulator."""
