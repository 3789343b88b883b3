"""``jaxfly sitl``: a simulated PX4 vehicle over MAVLink, backed by jaxfly's dynamics."""
