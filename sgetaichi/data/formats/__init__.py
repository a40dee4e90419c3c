"""Writers that put generated :class:`~sgetaichi.data.records.SceneRecord` s on disk in the real benchmarks' layouts."""
from .nuscenes_writer import NuScenesWriter, write_nuscenes
from .waymo_writer import WaymoWriter, write_waymo, WAYMO_SPLIT_DIRS

__all__ = ["NuScenesWriter", "write_nuscenes", "WaymoWriter", "write_waymo", "WAYMO_SPLIT_DIRS"]
