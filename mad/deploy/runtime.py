"""Running an exported policy with onnxruntime and numpy alone (no PyTorch), as onboard code would.

``DeployedPolicy(DIR)`` loads what ``mad export`` wrote (checking the manifest, the file hashes and, if given, the
camera and grid the caller feeds it), carries the recurrent state and the previous action, and maps one depth
image plus visual-inertial odometry and the target to a :class:`Setpoint`: the local-frame thrust-acceleration
command and its PX4-style form, an attitude quaternion and a normalised collective thrust.

Conventions: world frame z up (ENU-like), body x forward / z up (FLU-like), quaternions ``(w, x, y, z)`` body to
world. A PX4 bridge converts to NED / FRD as usual (MAVROS does: ``q_ned_frd = q_enu_to_ned * q * q_flu_to_frd``)
and sends the thrust as ``thrust_body = (0, 0, -thrust)``. ``hover_thrust`` is the vehicle's normalised thrust at
hover (PX4's ``MPC_THR_HOVER``); the command's magnitude scales it linearly (``thrust = hover * |a| / g``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MANIFEST = "policy.json"
SCHEMA = 1


class PolicyInputError(ValueError):
    """An input to :class:`DeployedPolicy` (or its files) that it refuses, with the field and the allowed range."""


@dataclass
class Odometry:
    """Visual-inertial odometry of ``B`` vehicles, world frame."""

    position: np.ndarray  # [B, 3] m
    velocity: np.ndarray  # [B, 3] m/s
    attitude: np.ndarray  # [B, 4] unit quaternion (w, x, y, z), body to world


@dataclass
class Setpoint:
    acceleration: np.ndarray  # [B, 3] thrust-acceleration command in the local (heading) frame, m/s^2
    attitude: np.ndarray  # [B, 4] attitude setpoint quaternion (w, x, y, z), body z along the command
    thrust: np.ndarray  # [B] normalised collective thrust in [0, 1]


class DeployedPolicy:
    """An exported policy and its recurrent state for ``batch`` vehicles. :meth:`reset` at the start of a flight
    (or for the vehicles that start one), :meth:`act` once per control period (``manifest["dynamics"]["dt"]``)."""

    def __init__(
        self,
        directory: str | Path,
        threads: int = 1,
        hover_thrust: float = 0.5,
        batch: int = 1,
        camera: dict | None = None,
        grid: dict | None = None,
    ):
        import onnxruntime

        self.directory = Path(directory)
        self.manifest = _read_manifest(self.directory)
        _check_integer("threads", threads, 1, 256)
        if not 0.0 < float(hover_thrust) <= 1.0:
            raise PolicyInputError(f"hover_thrust={hover_thrust!r} must lie in (0, 1] (normalised thrust at hover)")
        self.hover_thrust = float(hover_thrust)
        for name, expected in (("camera", camera), ("grid", grid)):
            if expected is not None:
                _check_same_definition(name, self.manifest[name], expected, self.directory)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        self.sessions = {}
        for name, file in self.manifest["files"].items():
            self.sessions[name] = onnxruntime.InferenceSession(
                str(self.directory / file), options, providers=["CPUExecutionProvider"]
            )
        camera_def = self.manifest["camera"]
        self.image_shape = (int(camera_def["height"]), int(camera_def["width"]))
        self.max_range = float(camera_def["max_range"])
        depth_input = self.sessions["policy"].get_inputs()[0]
        if list(depth_input.shape[1:]) != list(self.image_shape):
            raise PolicyInputError(
                f"{self.directory / self.manifest['files']['policy']} takes depth images of {depth_input.shape[1:]}, "
                f"its manifest says {list(self.image_shape)}: the files come from different exports"
            )
        state = self.manifest["state"]
        self.deter_size, self.stoch_size = int(state["deter"]), int(state["groups"]) * int(state["classes"])
        self.reset(batch)

    # ----------------------------------------------------------------------------------------------- state
    def reset(self, batch: int | None = None, starting: np.ndarray | None = None) -> None:
        """Start over: every vehicle (optionally with a new ``batch`` size), or only those where the bool mask
        ``starting`` [B] is true (their next :meth:`act` begins a new flight)."""
        if starting is not None:
            mask = np.asarray(starting)
            if mask.shape != (self.batch,) or mask.dtype != np.bool_:
                raise PolicyInputError(f"starting must be a bool array of shape ({self.batch},), got {_describe(mask)}")
            self.is_first |= mask
            return
        batch = self.batch if batch is None else batch
        _check_integer("batch", batch, 1, 4096)
        self.batch = batch
        self.deter = np.zeros((batch, self.deter_size), np.float32)
        self.stoch = np.zeros((batch, self.stoch_size), np.float32)
        self.previous_action = np.zeros((batch, 3), np.float32)
        self.is_first = np.ones(batch, np.bool_)

    # ------------------------------------------------------------------------------------------------- act
    def observe(self, odometry: Odometry, target, max_speed) -> np.ndarray:
        """The 9-d sensory vector [B, 9] the policy reads (``observation.onnx``)."""
        b = self.batch
        position = _vector("odometry.position", odometry.position, (b, 3))
        velocity = _vector("odometry.velocity", odometry.velocity, (b, 3))
        attitude = _quaternion("odometry.attitude", odometry.attitude, b)
        target = _vector("target", target, (b, 3))
        speed = _vector("max_speed", np.broadcast_to(np.asarray(max_speed, np.float32), (b,)), (b,))
        if (speed <= 0.0).any():
            raise PolicyInputError(f"max_speed must be positive (m/s), got {speed.min():g}")
        feed = {"position": position, "velocity": velocity, "attitude": attitude, "target": target, "max_speed": speed}
        return self.sessions["observation"].run(None, feed)[0]

    def act(self, depth, odometry: Odometry, target, max_speed) -> Setpoint:
        """One control step for ``B`` vehicles: ``depth`` [B, H, W] (m, z-depth; values past the camera range are
        read as no return), world-frame ``odometry`` and ``target`` [B, 3] (m), desired max speed (m/s, scalar or
        [B]). Returns the command and its attitude / thrust form; advances the recurrent state."""
        depth = _vector("depth", depth, (self.batch, *self.image_shape))
        if (depth < 0.0).any():
            raise PolicyInputError(f"depth must be >= 0 m (z-depth up to {self.max_range:g} m), got {depth.min():g}")
        depth = np.minimum(depth, np.float32(self.max_range))
        sensory = self.observe(odometry, target, max_speed)
        feed = {
            "depth": depth,
            "sensory": sensory,
            "deter": self.deter,
            "stoch": self.stoch,
            "previous_action": self.previous_action,
            "is_first": self.is_first,
        }
        command, action, self.deter, self.stoch = self.sessions["policy"].run(None, feed)
        self.previous_action = action
        self.is_first = np.zeros(self.batch, np.bool_)
        setpoint = {
            "command": command,
            "velocity": np.asarray(odometry.velocity, np.float32),
            "attitude": _quaternion("odometry.attitude", odometry.attitude, self.batch),
            "hover_thrust": np.full(self.batch, self.hover_thrust, np.float32),
        }
        attitude, thrust = self.sessions["setpoint"].run(None, setpoint)
        return Setpoint(command, attitude, thrust)


# --------------------------------------------------------------------------------------------- validation
def _read_manifest(directory: Path) -> dict:
    path = directory / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no exported policy in {str(directory)!r}: {MANIFEST} is missing (run mad export)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise PolicyInputError(f"{path} is not valid JSON: {error}") from None
    if manifest.get("schema") != SCHEMA:
        raise PolicyInputError(f"{path} has schema {manifest.get('schema')!r}; this runtime reads schema {SCHEMA}")
    for name, file in manifest["files"].items():
        graph = directory / file
        if not graph.is_file():
            raise FileNotFoundError(f"{graph} is missing ({name} graph of {path})")
        if hashlib.sha256(graph.read_bytes()).hexdigest() != manifest["sha256"][name]:
            raise PolicyInputError(
                f"{graph} does not match its SHA-256 in {path}: the files come from different exports"
            )
    return manifest


def _check_same_definition(name: str, exported: dict, expected: dict, directory: Path) -> None:
    """The camera / grid the caller will feed must be the one the model was built for."""
    differences = [
        f"{key}: model {exported.get(key)!r}, given {value!r}"
        for key, value in expected.items()
        if key in exported and _plain(exported[key]) != _plain(value)
    ]
    if differences:
        raise PolicyInputError(
            f"the policy in {str(directory)!r} was built for another {name}: {'; '.join(differences)}"
        )


def _plain(value):
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def _check_integer(name: str, value, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise PolicyInputError(f"{name}={value!r} must be an integer in [{low}, {high}]")


def _describe(value) -> str:
    return f"{type(value).__name__} of shape {getattr(value, 'shape', '?')} and dtype {getattr(value, 'dtype', '?')}"


def _vector(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a finite float32 array of ``shape``, or a clear error."""
    array = np.asarray(value)
    if array.dtype.kind not in "fiu":
        raise PolicyInputError(f"{name} must hold real numbers, got {_describe(array)}")
    if array.shape != shape:
        raise PolicyInputError(f"{name} must have shape {shape}, got {array.shape}")
    array = np.ascontiguousarray(array, np.float32)
    if not np.isfinite(array).all():
        raise PolicyInputError(f"{name} must be finite, got {int((~np.isfinite(array)).sum())} NaN / inf values")
    return array


def _quaternion(name: str, value, batch: int) -> np.ndarray:
    q = _vector(name, value, (batch, 4))
    norm = np.linalg.norm(q, axis=-1)
    if (np.abs(norm - 1.0) > 1e-3).any():
        raise PolicyInputError(
            f"{name} must be unit quaternions (w, x, y, z), got norms from {norm.min():g} to {norm.max():g}"
        )
    return q / norm[:, None]
