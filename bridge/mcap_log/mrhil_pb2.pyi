from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Direction(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DIRECTION_UNSPECIFIED: _ClassVar[Direction]
    RX: _ClassVar[Direction]
    TX: _ClassVar[Direction]
DIRECTION_UNSPECIFIED: Direction
RX: Direction
TX: Direction

class CanFrame(_message.Message):
    __slots__ = ("timestamp_ns", "id", "is_extended", "dlc", "data", "is_fd", "is_error", "is_remote", "bitrate_switch", "error_state_indicator", "direction", "channel", "sim_time_ns")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    ID_FIELD_NUMBER: _ClassVar[int]
    IS_EXTENDED_FIELD_NUMBER: _ClassVar[int]
    DLC_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    IS_FD_FIELD_NUMBER: _ClassVar[int]
    IS_ERROR_FIELD_NUMBER: _ClassVar[int]
    IS_REMOTE_FIELD_NUMBER: _ClassVar[int]
    BITRATE_SWITCH_FIELD_NUMBER: _ClassVar[int]
    ERROR_STATE_INDICATOR_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    id: int
    is_extended: bool
    dlc: int
    data: bytes
    is_fd: bool
    is_error: bool
    is_remote: bool
    bitrate_switch: bool
    error_state_indicator: bool
    direction: Direction
    channel: str
    sim_time_ns: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., id: _Optional[int] = ..., is_extended: _Optional[bool] = ..., dlc: _Optional[int] = ..., data: _Optional[bytes] = ..., is_fd: _Optional[bool] = ..., is_error: _Optional[bool] = ..., is_remote: _Optional[bool] = ..., bitrate_switch: _Optional[bool] = ..., error_state_indicator: _Optional[bool] = ..., direction: _Optional[_Union[Direction, str]] = ..., channel: _Optional[str] = ..., sim_time_ns: _Optional[int] = ...) -> None: ...

class SensorSignals(_message.Message):
    __slots__ = ("timestamp_ns", "corner", "counter", "displacement_m", "velocity_mps", "velocity_valid", "alive", "sim_time_ns")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    CORNER_FIELD_NUMBER: _ClassVar[int]
    COUNTER_FIELD_NUMBER: _ClassVar[int]
    DISPLACEMENT_M_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_MPS_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_VALID_FIELD_NUMBER: _ClassVar[int]
    ALIVE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    corner: int
    counter: int
    displacement_m: float
    velocity_mps: float
    velocity_valid: bool
    alive: int
    sim_time_ns: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., corner: _Optional[int] = ..., counter: _Optional[int] = ..., displacement_m: _Optional[float] = ..., velocity_mps: _Optional[float] = ..., velocity_valid: _Optional[bool] = ..., alive: _Optional[int] = ..., sim_time_ns: _Optional[int] = ...) -> None: ...

class DamperCommand(_message.Message):
    __slots__ = ("timestamp_ns", "corner", "counter_echo", "current1_a", "current2_a", "mode", "alive", "sim_time_ns")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    CORNER_FIELD_NUMBER: _ClassVar[int]
    COUNTER_ECHO_FIELD_NUMBER: _ClassVar[int]
    CURRENT1_A_FIELD_NUMBER: _ClassVar[int]
    CURRENT2_A_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    ALIVE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    corner: int
    counter_echo: int
    current1_a: float
    current2_a: float
    mode: str
    alive: int
    sim_time_ns: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., corner: _Optional[int] = ..., counter_echo: _Optional[int] = ..., current1_a: _Optional[float] = ..., current2_a: _Optional[float] = ..., mode: _Optional[str] = ..., alive: _Optional[int] = ..., sim_time_ns: _Optional[int] = ...) -> None: ...

class StatusSignals(_message.Message):
    __slots__ = ("timestamp_ns", "kind", "corner", "state", "faults", "overruns", "alive", "sim_time_ns")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    CORNER_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    FAULTS_FIELD_NUMBER: _ClassVar[int]
    OVERRUNS_FIELD_NUMBER: _ClassVar[int]
    ALIVE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    kind: str
    corner: int
    state: int
    faults: int
    overruns: int
    alive: int
    sim_time_ns: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., kind: _Optional[str] = ..., corner: _Optional[int] = ..., state: _Optional[int] = ..., faults: _Optional[int] = ..., overruns: _Optional[int] = ..., alive: _Optional[int] = ..., sim_time_ns: _Optional[int] = ...) -> None: ...

class PlantState(_message.Message):
    __slots__ = ("timestamp_ns", "step", "y_m", "z_mps", "x_m", "road_m", "u1", "u2", "current1_a", "current2_a", "fail_safe", "sim_time_ns", "corner")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    Z_MPS_FIELD_NUMBER: _ClassVar[int]
    X_M_FIELD_NUMBER: _ClassVar[int]
    ROAD_M_FIELD_NUMBER: _ClassVar[int]
    U1_FIELD_NUMBER: _ClassVar[int]
    U2_FIELD_NUMBER: _ClassVar[int]
    CURRENT1_A_FIELD_NUMBER: _ClassVar[int]
    CURRENT2_A_FIELD_NUMBER: _ClassVar[int]
    FAIL_SAFE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    CORNER_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    step: int
    y_m: float
    z_mps: float
    x_m: float
    road_m: float
    u1: float
    u2: float
    current1_a: float
    current2_a: float
    fail_safe: bool
    sim_time_ns: int
    corner: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., step: _Optional[int] = ..., y_m: _Optional[float] = ..., z_mps: _Optional[float] = ..., x_m: _Optional[float] = ..., road_m: _Optional[float] = ..., u1: _Optional[float] = ..., u2: _Optional[float] = ..., current1_a: _Optional[float] = ..., current2_a: _Optional[float] = ..., fail_safe: _Optional[bool] = ..., sim_time_ns: _Optional[int] = ..., corner: _Optional[int] = ...) -> None: ...

class ControllerState(_message.Message):
    __slots__ = ("timestamp_ns", "counter", "y_m", "z_mps", "z_source", "u1", "u2", "current1_raw_a", "current2_raw_a", "current1_a", "current2_a", "clipped", "mode", "state", "faults", "latency_ns", "sim_time_ns", "corner")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    COUNTER_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    Z_MPS_FIELD_NUMBER: _ClassVar[int]
    Z_SOURCE_FIELD_NUMBER: _ClassVar[int]
    U1_FIELD_NUMBER: _ClassVar[int]
    U2_FIELD_NUMBER: _ClassVar[int]
    CURRENT1_RAW_A_FIELD_NUMBER: _ClassVar[int]
    CURRENT2_RAW_A_FIELD_NUMBER: _ClassVar[int]
    CURRENT1_A_FIELD_NUMBER: _ClassVar[int]
    CURRENT2_A_FIELD_NUMBER: _ClassVar[int]
    CLIPPED_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    FAULTS_FIELD_NUMBER: _ClassVar[int]
    LATENCY_NS_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    CORNER_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    counter: int
    y_m: float
    z_mps: float
    z_source: str
    u1: float
    u2: float
    current1_raw_a: float
    current2_raw_a: float
    current1_a: float
    current2_a: float
    clipped: bool
    mode: str
    state: str
    faults: int
    latency_ns: int
    sim_time_ns: int
    corner: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., counter: _Optional[int] = ..., y_m: _Optional[float] = ..., z_mps: _Optional[float] = ..., z_source: _Optional[str] = ..., u1: _Optional[float] = ..., u2: _Optional[float] = ..., current1_raw_a: _Optional[float] = ..., current2_raw_a: _Optional[float] = ..., current1_a: _Optional[float] = ..., current2_a: _Optional[float] = ..., clipped: _Optional[bool] = ..., mode: _Optional[str] = ..., state: _Optional[str] = ..., faults: _Optional[int] = ..., latency_ns: _Optional[int] = ..., sim_time_ns: _Optional[int] = ..., corner: _Optional[int] = ...) -> None: ...

class ControllerEvent(_message.Message):
    __slots__ = ("timestamp_ns", "kind", "counter", "text", "sim_time_ns")
    class Kind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        NOTE: _ClassVar[ControllerEvent.Kind]
        SUPERSEDED: _ClassVar[ControllerEvent.Kind]
        STOPPED: _ClassVar[ControllerEvent.Kind]
    NOTE: ControllerEvent.Kind
    SUPERSEDED: ControllerEvent.Kind
    STOPPED: ControllerEvent.Kind
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    COUNTER_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    kind: ControllerEvent.Kind
    counter: int
    text: str
    sim_time_ns: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., kind: _Optional[_Union[ControllerEvent.Kind, str]] = ..., counter: _Optional[int] = ..., text: _Optional[str] = ..., sim_time_ns: _Optional[int] = ...) -> None: ...
