"""Visual localization in a2pm maps, in hloc's steps.

maps (:mod:`.maps`: build a map with a2pm's SfM, import a COLMAP / hloc model, load,
describe) -> retrieval (:mod:`.retrieval`: VLAD over the map's own local features, no
downloaded weights) -> localize (:mod:`.localize`: matches with the retrieved database
images -> 2D-3D correspondences through their keypoints' 3D points -> pycolmap's absolute
pose) -> files (:mod:`.files`: query lists, hloc's results file).  :mod:`.archive` packs a
map into one tar.gz and unpacks one safely.  ``a2pm map ...`` and ``a2pm localize`` run
them (:mod:`.cli`); docs/localization.md has the formats and the measured defaults.
"""

from .archive import pack, unpack
from .localize import Localizer, default_conf, localize
from .maps import Map, build, import_model, info, verify
from .retrieval import RetrievalIndex

__all__ = ["Map", "build", "import_model", "info", "verify", "pack", "unpack", "Localizer",
           "localize", "default_conf", "RetrievalIndex"]
