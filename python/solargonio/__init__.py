"""solargonio: shape and reflectance from colour image sequences under the moving sun.

A thin face over the compiled kernels (`solargonio._core`) and the Python
stages. Public names are imported one by one and listed in ``__all__``.
"""

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError

__version__ = _core.__version__

__all__ = [
    "__version__",
    "DegenerateSceneError",
    "InputError",
]

# Each area adds its public names in its own block below (keeps merges clean).

# --- separation (issue 2) ---
from solargonio.separation import Separation, separate  # noqa: E402

__all__ += ["Separation", "separate"]

# --- illuminant (issue 2) ---
from solargonio.illuminant import IlluminantEstimate, estimate_illuminant  # noqa: E402

__all__ += ["IlluminantEstimate", "estimate_illuminant"]

# --- io (issue 2) ---
from solargonio.io import (  # noqa: E402
    list_frames,
    read_exr,
    read_image,
    read_stack,
    write_exr,
    write_png_preview,
)

__all__ += [
    "list_frames",
    "read_exr",
    "read_image",
    "read_stack",
    "write_exr",
    "write_png_preview",
]

# --- synth (issue 2) ---
from solargonio import synth  # noqa: E402

__all__ += ["synth"]

# --- sun, geo, camera, timelapse (issue 3) ---
from solargonio.camera import Camera  # noqa: E402
from solargonio.geo import LookAt, Site, look_at  # noqa: E402
from solargonio.sun import (  # noqa: E402
    SunPathGeometry,
    SunPosition,
    sun_path_geometry,
    sun_position,
    sun_vectors_enu,
)
from solargonio.timelapse import Timelapse, load_timelapse  # noqa: E402

__all__ += [
    "Camera",
    "LookAt",
    "Site",
    "look_at",
    "SunPathGeometry",
    "SunPosition",
    "sun_path_geometry",
    "sun_position",
    "sun_vectors_enu",
    "Timelapse",
    "load_timelapse",
]

# --- integrate, mesh (issue 4) ---
from solargonio.integrate import Integration, integrate  # noqa: E402
from solargonio.mesh import Mesh, adaptive_mesh, grid_mesh  # noqa: E402

__all__ += ["Integration", "integrate", "Mesh", "adaptive_mesh", "grid_mesh"]

# --- outdoor (issue 5) ---
# pipeline
from solargonio.outdoor import OutdoorResult, input_from_arrays, run_outdoor  # noqa: E402
from solargonio.sky import SkyEstimate, constant_sky, estimate_sky, find_shadow_region  # noqa: E402

__all__ += ["SkyEstimate", "constant_sky", "estimate_sky", "find_shadow_region"]
__all__ += ["OutdoorResult", "input_from_arrays", "run_outdoor"]
# normals/ambiguity
from solargonio.normals import (  # noqa: E402
    FitFlag,
    NormalsFit,
    PeakFlag,
    PeakNormals,
    fit_normals,
    thesis_normals,
)

__all__ += ["FitFlag", "NormalsFit", "PeakFlag", "PeakNormals", "fit_normals", "thesis_normals"]
from solargonio.ambiguity import (  # noqa: E402
    AmbiguityFlag,
    AmbiguityResolution,
    resolve_ambiguity,
    resolve_fit,
)

__all__ += ["AmbiguityFlag", "AmbiguityResolution", "resolve_ambiguity", "resolve_fit"]
# albedo evidence at the equinox
from solargonio.albedo import EquinoxFlag, EquinoxNormals, equinox_normals  # noqa: E402

__all__ += ["EquinoxFlag", "EquinoxNormals", "equinox_normals"]

# --- indoor (issue 6) ---
from solargonio.indoor import IndoorFit, IndoorResult, run_indoor  # noqa: E402
from solargonio.rig import Diffuser, Rig, load_rig, parse_rig  # noqa: E402

__all__ += ["Diffuser", "IndoorFit", "IndoorResult", "Rig", "load_rig", "parse_rig", "run_indoor"]

# --- capture (issue 7) ---
