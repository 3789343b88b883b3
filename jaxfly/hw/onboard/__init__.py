"""The onboard runtime: camera sources, stages, the mission loop, ``jaxfly onboard``."""
