"""invlight: a differentiable model of OpenGL's fixed-function lighting, and its inverse."""

import importlib.metadata

from . import _imports  # noqa: F401  (first: it imports JAX, faster)
from ._cache import cache_folder as cache_folder
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._cache import source_digest as source_digest
from ._camera import look_at as look_at
from ._camera import orbit as orbit
from ._camera import orthographic as orthographic
from ._camera import perspective as perspective
from ._check import ViewCheck as ViewCheck
from ._check import check_cameras as check_cameras
from ._errors import InvlightError as InvlightError
from ._image import image_bits as image_bits
from ._image import read_image as read_image
from ._image import write_atomically as write_atomically
from ._image import write_image as write_image
from ._imports import initialize_lapack as initialize_lapack
from ._mesh import Mesh as Mesh
from ._records import NO_SPOT as NO_SPOT
from ._records import RANGES as RANGES
from ._records import Light as Light
from ._records import LightModel as LightModel
from ._records import Material as Material
from ._render import Chunk as Chunk
from ._render import Frames as Frames
from ._render import blend as blend
from ._render import gbuffers as gbuffers
from ._render import on_device as on_device
from ._render import prepare as prepare
from ._render import render as render
from ._render import shade_basis as shade_basis
from ._render import shade_frames as shade_frames
from ._render import shade_frames_soa as shade_frames_soa
from ._render import shade_points as shade_points
from ._render import with_light_geometry as with_light_geometry
from ._render import without_light_geometry as without_light_geometry
from ._scene import FREE_FIELDS as FREE_FIELDS
from ._scene import SHADINGS as SHADINGS
from ._scene import Scene as Scene
from ._scene import View as View
from ._scene import check_free as check_free
from ._scene import load_images as load_images
from ._scene import load_scene as load_scene
from ._scene import save_scene as save_scene
from ._scene import scene_file as scene_file
from ._scene import scene_to_dict as scene_to_dict
from ._shade import basis_channel as basis_channel
from ._shade import basis_colours as basis_colours
from ._shade import shade as shade
from ._shade import shade_basis_soa as shade_basis_soa
from ._shade import shade_soa as shade_soa

__version__ = importlib.metadata.version("invlight")
