"""invlight: a differentiable model of OpenGL's fixed-function lighting, and its inverse."""

import importlib.metadata

from ._errors import InvlightError as InvlightError
from ._records import Light as Light
from ._records import LightModel as LightModel
from ._records import Material as Material
from ._shade import shade as shade

__version__ = importlib.metadata.version("invlight")
