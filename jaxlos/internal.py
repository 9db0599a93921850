"""Plumbing that jaxlos' own commands share (the tuner, the sweep, freqresp): atomic
output files, locked output folders, size limits, the variants layer's draws, groups and
chunks, config-key helpers.

No stability promise: these names may change or go between versions. What users build
on is the top-level `jaxlos` namespace (``jaxlos.__all__``).
"""

from ._config import ConfigReader as ConfigReader
from ._config import check_depth as check_depth
from ._config import set_key as set_key
from ._config import split_key as split_key
from ._devices import chunk_size as chunk_size
from ._devices import spread as spread
from ._io import OutDirError as OutDirError
from ._io import atomic_write as atomic_write
from ._io import claim_out_dir as claim_out_dir
from ._io import write_json as write_json
from ._io import write_npz as write_npz
from ._sizes import MAX_VARIANT_STEPS as MAX_VARIANT_STEPS
from ._sizes import MAX_VARIANTS as MAX_VARIANTS
from ._sizes import SizeError as SizeError
from ._sizes import check_size as check_size
from ._variants import STRUCTURAL_KEYS as STRUCTURAL_KEYS
from ._variants import Chunk as Chunk
from ._variants import Draw as Draw
from ._variants import Group as Group
from ._variants import draw_values as draw_values
from ._variants import group_by_structure as group_by_structure
from ._variants import parse_draw as parse_draw
from ._variants import plan_chunks as plan_chunks
from ._variants import split_chunks as split_chunks
