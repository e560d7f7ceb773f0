"""sipnav: anatomy-aware probe servoing to the standardized imaging plane (SIP) in robotic lung ultrasound.

Implements Ma et al., "Guiding the Last Centimeter", IEEE T-ASE (arXiv 2406.11523), with an
embedded lung-ultrasound simulator as the default world.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]

import logging as _logging

# A library logs, the application decides where it goes (the CLI configures it).
_logging.getLogger("sipnav").addHandler(_logging.NullHandler())
