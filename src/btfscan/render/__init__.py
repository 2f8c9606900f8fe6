"""Rendering BTFs on shapes: the paper's evaluation by renderings (paper §V, Fig. 6).

Shapes (plane, sphere, cylinder, draped cloth, any OBJ/PLY mesh with UVs) are
rasterised with a z-buffer; each pixel looks the BTF up in its tangent frame,
interpolating barycentrically between the sampled light and view directions and
bilinearly between texels, the texture mapped at its physical scale (the store's
``pixel_pitch_mm``) and wrapped as a tile. Lights: directional, point and
environment maps. Units and conventions: ``docs/rendering.md`` and
``docs/conventions.md``.

>>> from btfscan.render import Scene, DirectionalLight, Camera, lambertian_btf, render
>>> img = render(lambertian_btf(albedo=0.8), Scene(shape="sphere", width=32, height=32,
...              light=DirectionalLight((0.0, 0.0, 1.0))))
>>> img.shape, img.dtype.name
((32, 32, 3), 'float32')
"""

from btfscan.render._btf import ArrayBTF, BtfSource, as_btf, direction_index, lambertian_btf
from btfscan.render._envmap import ENV_MAPS, load_environment, prefilter, sky_map, studio_map
from btfscan.render._image import read_image, save_image
from btfscan.render._lookup import barycentric_taps, hemisphere_weights, table_for
from btfscan.render._mesh import SHAPES, Mesh, cloth, cylinder, load_mesh, make_shape, plane, sphere
from btfscan.render._raster import Camera, GBuffer, gbuffer
from btfscan.render._render import (
    SCENE_PRESETS,
    DirectionalLight,
    EnvironmentLight,
    PointLight,
    Scene,
    load_scene,
    render,
    scene_from_dict,
)
from btfscan.render._svbrdf import compare_renderings, load_svbrdf, render_svbrdf, side_by_side

__all__ = [
    "ArrayBTF",
    "BtfSource",
    "Camera",
    "DirectionalLight",
    "ENV_MAPS",
    "EnvironmentLight",
    "GBuffer",
    "Mesh",
    "PointLight",
    "SCENE_PRESETS",
    "SHAPES",
    "Scene",
    "compare_renderings",
    "load_svbrdf",
    "render_svbrdf",
    "side_by_side",
    "as_btf",
    "barycentric_taps",
    "cloth",
    "cylinder",
    "direction_index",
    "gbuffer",
    "hemisphere_weights",
    "lambertian_btf",
    "load_environment",
    "load_mesh",
    "load_scene",
    "make_shape",
    "plane",
    "prefilter",
    "read_image",
    "render",
    "save_image",
    "scene_from_dict",
    "sky_map",
    "sphere",
    "studio_map",
    "table_for",
]
