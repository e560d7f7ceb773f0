"""OpenIGTLink IMAGE streams (``pyigtl``): the protocol PLUS, 3D Slicer and most research scanners speak.

:class:`IGTLImageSource` is an :class:`~sipnav.nav.session.ImageSource` that
receives IMAGE messages from a server (PLUS's ``PlusServer`` streaming a
Clarius, or :class:`IGTLImageServer` streaming the simulator); it reads the
frame's acquisition time from the message's time stamp and its geometry from
the message's IJK-to-world matrix, which sipnav reads as IJK-to-*probe* [mm]:
column ``i`` along probe x, row ``j`` along probe z, index ``k`` along probe y,
voxel centres at whole indices (the ITK and OpenIGTLink convention)::

    [[dx, 0,  0, x_min + dx/2],
     [0,  0,  1, 0           ],
     [0,  dz, 0, z_min + dz/2],
     [0,  0,  0, 1           ]]

A stream whose matrix is not of this form (an image frame still to be
calibrated to the probe) takes its geometry from the rig file's calibration or
from the fan in the image instead.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from ..sim.probe import ImageGeometry
from ..sim.world import Frame
from .sources import _GeometrySource, scanner_frame, to_grey

__all__ = ["IGTLImageServer", "IGTLImageSource", "geometry_from_matrix", "geometry_matrix"]

log = logging.getLogger(__name__)

#: Default device name of the image stream (PLUS names its streams ``Image_<frame>``).
DEVICE = "Image_Probe"


def _check_port(owner: str, port) -> None:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise ValueError(f"{owner}: port={port!r} must be an integer in [1, 65535]")


def geometry_matrix(geometry: ImageGeometry) -> np.ndarray:
    """IJK-to-probe matrix ``(4, 4)`` [mm] of an image with this geometry (see the module docstring)."""
    g = geometry
    return np.array([[g.dx_mm, 0.0, 0.0, g.x_min_mm + 0.5 * g.dx_mm],
                     [0.0, 0.0, 1.0, 0.0],
                     [0.0, g.dz_mm, 0.0, g.z_min_mm + 0.5 * g.dz_mm],
                     [0.0, 0.0, 0.0, 1.0]])


def geometry_from_matrix(matrix: np.ndarray, shape: tuple[int, int], tol: float = 1e-4) -> ImageGeometry | None:
    """The geometry an IJK-to-probe ``matrix`` gives an ``(H, W)`` image; None if the matrix is not of sipnav's
    form (rotated, or another world frame), so the geometry must come from elsewhere."""
    m = np.asarray(matrix, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        return None
    dx, dz = m[0, 0], m[2, 1]
    pattern = m.copy()
    pattern[0, 0] = pattern[2, 1] = pattern[0, 3] = pattern[2, 3] = 0.0
    expect = np.zeros((4, 4))
    expect[1, 2] = expect[3, 3] = 1.0
    if not (dx > 0 and dz > 0) or np.max(np.abs(pattern - expect)) > tol:
        return None
    h, w = shape
    x_min, z_min = m[0, 3] - 0.5 * dx, m[2, 3] - 0.5 * dz
    return ImageGeometry(width=int(w), height=int(h), x_min_mm=float(x_min), x_max_mm=float(x_min + w * dx),
                         z_min_mm=float(z_min), z_max_mm=float(z_min + h * dz))


class IGTLImageSource:
    """Frames from an OpenIGTLink server.

    Parameters
    ----------
    host, port: the server (PLUS's default port is 18944).
    device: device name of the image stream (None: any IMAGE message).
    geometry, calibration: used when the stream's matrix is not sipnav's IJK-to-probe form (a geometry, or a
        function of the frame shape; neither: found from the fan, with ``depth_mm`` or ``face_radius_mm``).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 18944, device: str | None = DEVICE,
                 geometry: ImageGeometry | None = None, depth_mm: float | None = None,
                 face_radius_mm: float | None = None, calibration=None) -> None:
        import pyigtl

        _check_port("IGTLImageSource", port)
        self.host, self.port, self.device = host, port, device
        self.client = pyigtl.OpenIGTLinkClient(host=host, port=port, start_now=True)
        self._geo = _GeometrySource(geometry, depth_mm, face_radius_mm, calibration)
        self._last_t: float | None = None
        self.received = 0
        self.refused = 0

    @property
    def connected(self) -> bool:
        return bool(self.client.is_connected())

    def wait_connected(self, timeout_s: float = 5.0) -> bool:
        end = time.monotonic() + timeout_s
        while not self.connected and time.monotonic() < end:
            time.sleep(0.01)
        return self.connected

    def render(self, T_base_probe: np.ndarray | None = None, t: float | None = None) -> Frame | None:
        """The newest IMAGE message received since the last call (older ones are skipped), or None."""
        newest = None
        for msg in self.client.get_latest_messages():
            if getattr(msg, "message_type", "") != "IMAGE" or (self.device and msg.device_name != self.device):
                continue
            newest = msg
        if newest is None:
            return None
        stamp = float(newest.timestamp)
        if self._last_t is not None and stamp <= self._last_t:
            self.refused += 1  # a repeated or out-of-order stamp is no new frame
            return None
        voxels = np.asarray(newest.image)
        try:
            image = to_grey(voxels[0] if voxels.ndim == 3 and voxels.shape[0] == 1 else voxels, "IGTL IMAGE")
        except ValueError as exc:
            self.refused += 1
            log.warning("IGTL image refused: %s", exc)
            return None
        self._last_t = stamp
        self.received += 1
        geometry = geometry_from_matrix(newest.ijk_to_world_matrix, image.shape) or self._geo.geometry_for(image)
        if geometry is None or not math.isfinite(stamp):
            self.refused += 1
            return None
        return scanner_frame(image, stamp, geometry)

    def close(self) -> None:
        self.client.stop()


class IGTLImageServer:
    """Streams frames as OpenIGTLink IMAGE messages (the simulator's scanner side; what PLUS does for a probe)."""

    def __init__(self, port: int = 18944, device: str = DEVICE) -> None:
        import pyigtl

        _check_port("IGTLImageServer", port)
        self.port, self.device = port, device
        try:
            self.server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
        except OSError as exc:
            raise ConnectionError(f"IGTLImageServer: cannot listen on port {port} ({exc})") from exc
        self.sent = 0

    @property
    def connected(self) -> bool:
        return bool(self.server.is_connected())

    def send(self, image: np.ndarray, t: float, geometry: ImageGeometry) -> bool:
        """Queue one frame ``image: (H, W) uint8`` acquired at ``t`` [s]; False (nothing queued) with no client,
        so a server with no one listening does not pile frames up."""
        import pyigtl

        if not self.connected:
            return False
        msg = pyigtl.ImageMessage(np.ascontiguousarray(image)[np.newaxis], ijk_to_world_matrix=geometry_matrix(geometry),
                                  timestamp=float(t), device_name=self.device)
        self.server.send_message(msg, wait=False)
        self.sent += 1
        return True

    def close(self) -> None:
        self.server.stop()
