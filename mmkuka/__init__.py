"""mmkuka: a Python stand-in for a KUKA robot talking to Mech-Mind's measurement system.

The KRL-named routines (``MM_Init_Socket``, ``MSR_Start_Measure`` ...) and their
results; :class:`Client`, the Pythonic API; the errors, the configuration and the
calibration types. The emulator lives in :mod:`mmkuka.emulator`, the wire profile
and codec in :mod:`mmkuka.protocol`.
"""

import logging

from mmkuka import _deprecated
from mmkuka._calibration import (
    CalibrationPoint,
    CalibrationResult,
    CalibrationStep,
    Joints,
    Move,
    MoveKind,
    Pose,
    RobotMotion,
    SimulatedRobot,
    TargetKind,
    Workspace,
)
from mmkuka._client import Client, EndMeasureResult, Exchange, StartMeasureResult
from mmkuka._config import EkiConfig, load_config
from mmkuka._errors import (
    CalibrationFailed,
    CalibrationLimitExceeded,
    CommunicationError,
    ConfigError,
    ConnectError,
    ConnectTimeout,
    InvalidArgument,
    LocalProtocolError,
    MissingDependency,
    MmkukaError,
    MoveError,
    MsrError,
    NotInitializedError,
    ProtocolError,
    RemoteProtocolError,
    ReplyTimeout,
    RequestError,
    TraceFormatError,
)
from mmkuka._krl import (
    MSR_SW_PROJ,
    EndMeasureOut,
    FailedCount,
    KrlSession,
    MM_Calib,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Set_Piece_Info,
    MSR_Start_Measure,
    MSR_View_Piece_Data,
    StartMeasureOut,
    current_session,
)
from mmkuka._status import Status, describe
from mmkuka._trace import TraceWriter, read_trace
from mmkuka._transport import Flags
from mmkuka.protocol import DEFAULT_PROFILE, WireProfile, load_profile

__version__ = "0.2.0.dev0"

# A library never configures logging; without a handler, warnings would go to stderr.
logging.getLogger("mmkuka").addHandler(logging.NullHandler())
_deprecated.install()

__all__ = [
    "DEFAULT_PROFILE",
    "MSR_SW_PROJ",
    "CalibrationFailed",
    "CalibrationLimitExceeded",
    "CalibrationPoint",
    "CalibrationResult",
    "CalibrationStep",
    "Client",
    "CommunicationError",
    "ConfigError",
    "ConnectError",
    "ConnectTimeout",
    "EkiConfig",
    "EndMeasureOut",
    "EndMeasureResult",
    "Exchange",
    "FailedCount",
    "Flags",
    "InvalidArgument",
    "Joints",
    "KrlSession",
    "LocalProtocolError",
    "MM_Calib",
    "MM_Init_Socket",
    "MSR_End_Measure",
    "MSR_Measure_Feature",
    "MSR_Set_Piece_Info",
    "MSR_Start_Measure",
    "MSR_View_Piece_Data",
    "MissingDependency",
    "MmkukaError",
    "Move",
    "MoveError",
    "MoveKind",
    "MsrError",
    "NotInitializedError",
    "Pose",
    "ProtocolError",
    "RemoteProtocolError",
    "ReplyTimeout",
    "RequestError",
    "RobotMotion",
    "SimulatedRobot",
    "StartMeasureOut",
    "StartMeasureResult",
    "Status",
    "TargetKind",
    "TraceFormatError",
    "TraceWriter",
    "WireProfile",
    "Workspace",
    "__version__",
    "current_session",
    "describe",
    "load_config",
    "load_profile",
    "read_trace",
]


def __getattr__(name: str) -> object:
    """Names kept for one release after they were dropped (warn, then hand them out)."""
    if name == "StatusResult":
        import warnings

        from mmkuka._client import StatusResult

        warnings.warn(
            "mmkuka.StatusResult is deprecated and will be removed in mmkuka 0.3: the "
            "status-only Client methods return None since 0.2",
            DeprecationWarning,
            stacklevel=2,
        )
        return StatusResult
    raise AttributeError(f"module 'mmkuka' has no attribute {name!r}")
