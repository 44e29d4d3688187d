"""Running an exported policy with onnxruntime, numpy and numba alone (no PyTorch), as onboard code would.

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
import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

MANIFEST = "policy.json"
SCHEMA = 2  # manifest schema written by mad.deploy.export (2: the latent_noise input)


LATENTS = ("mode", "sample")  # how the posterior latent is taken (see DeployedPolicy)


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
    (or for the vehicles that start one), :meth:`act` once per control period (``manifest["dynamics"]["dt"]``).
    ``latent``: act on the posterior's latent ``mode`` (deterministic) or on a ``sample`` of it, drawn from a
    generator seeded with ``seed`` (the behaviour the actor was trained on)."""

    def __init__(
        self,
        directory: str | Path,
        threads: int = 1,
        hover_thrust: float = 0.5,
        batch: int = 1,
        camera: dict | None = None,
        grid: dict | None = None,
        precision: str = "float32",
        latent: str = "mode",
        seed: int = 0,
    ):
        import onnxruntime

        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        _check_integer("threads", threads, 1, 256)
        if not 0.0 < float(hover_thrust) <= 1.0:
            raise PolicyInputError(f"hover_thrust={hover_thrust!r} must lie in (0, 1] (normalised thrust at hover)")
        self.hover_thrust = float(hover_thrust)
        if latent not in LATENTS:
            raise PolicyInputError(f"latent={latent!r} must be one of {', '.join(LATENTS)}")
        self.latent, self.generator = latent, np.random.default_rng(seed)
        for name, expected in (("camera", camera), ("grid", grid)):
            if expected is not None:
                _check_same_definition(name, self.manifest[name], expected, self.directory)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        if precision not in self.manifest["files"]:
            listed = ", ".join(self.manifest["files"])
            raise PolicyInputError(f"precision={precision!r} is not in this export; it has {listed}")
        self.precision = precision
        path = self.directory / self.manifest["files"][precision]
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        camera_def = self.manifest["camera"]
        self.image_shape = (int(camera_def["height"]), int(camera_def["width"]))
        self.max_range = float(camera_def["max_range"])
        depth_input = self.session.get_inputs()[0]
        if list(depth_input.shape[1:]) != list(self.image_shape):
            raise PolicyInputError(
                f"{path} takes depth images of {depth_input.shape[1:]}, its manifest says {list(self.image_shape)}: "
                "the files come from different exports"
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
        """The 9-d sensory vector [B, 9] the policy reads (:func:`odometry_observation`)."""
        return odometry_observation(*self._checked(odometry, target, max_speed))

    def act(self, depth, odometry: Odometry, target, max_speed) -> Setpoint:
        """One control step for ``B`` vehicles: ``depth`` [B, H, W] (m, z-depth; values past the camera range are
        read as no return), world-frame ``odometry`` and ``target`` [B, 3] (m), desired max speed (m/s, scalar or
        [B]). Returns the command and its attitude / thrust form; advances the recurrent state."""
        depth = _vector("depth", depth, (self.batch, *self.image_shape))
        if (depth < 0.0).any():
            raise PolicyInputError(f"depth must be >= 0 m (z-depth up to {self.max_range:g} m), got {depth.min():g}")
        depth = np.minimum(depth, np.float32(self.max_range))
        position, velocity, attitude, target, speed = self._checked(odometry, target, max_speed)
        feed = {
            "depth": depth,
            "sensory": odometry_observation(position, velocity, attitude, target, speed),
            "deter": self.deter,
            "stoch": self.stoch,
            "previous_action": self.previous_action,
            "is_first": self.is_first,
            "latent_noise": self.latent_noise(),
        }
        command, action, self.deter, self.stoch = self.session.run(None, feed)
        self.previous_action = action
        self.is_first = np.zeros(self.batch, np.bool_)
        dynamics = self.manifest["dynamics"]
        quaternion, thrust = attitude_setpoint(
            command, velocity, attitude, self.hover_thrust, dynamics["gravity"], dynamics["heading_gain"]
        )
        return Setpoint(command, quaternion, thrust)

    def latent_noise(self) -> np.ndarray:
        """[B, G C] uniforms for the posterior's Gumbel-max draw: 0.5 everywhere (the mode) or fresh samples."""
        shape = (self.batch, self.stoch_size)
        if self.latent == "mode":
            return np.full(shape, 0.5, np.float32)
        return self.generator.random(shape, dtype=np.float32)

    def _checked(self, odometry: Odometry, target, max_speed) -> tuple[np.ndarray, ...]:
        b = self.batch
        position = _vector("odometry.position", odometry.position, (b, 3))
        velocity = _vector("odometry.velocity", odometry.velocity, (b, 3))
        attitude = _quaternion("odometry.attitude", odometry.attitude, b)
        target = _vector("target", target, (b, 3))
        speed = _vector("max_speed", np.broadcast_to(np.asarray(max_speed, np.float32), (b,)), (b,))
        if (speed <= 0.0).any():
            raise PolicyInputError(f"max_speed must be positive (m/s), got {speed.min():g}")
        return position, velocity, attitude, target, speed


# ------------------------------------------------------------------------------ flight-controller interface
# Ports of the simulator's frames (mad.sim.frames, envs.navigation.local_observation), pinned to them by tests.
# Compiled per-vehicle loops: numpy calls cost microseconds each on arrays this small, which at batch 1 would add
# more than the policy graph itself.
@numba.njit(cache=True)
def _axes(q) -> tuple:
    """(body x, body z) of one unit quaternion (w, x, y, z) in the world frame: the rotation's first and last
    columns."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    body_x = (1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y))
    body_z = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    return body_x, body_z


@numba.njit(cache=True)
def _heading(body_x) -> tuple:
    """Unit horizontal heading (the local frame's x axis): the horizontal direction of body x."""
    length = max(math.sqrt(body_x[0] * body_x[0] + body_x[1] * body_x[1]), 1e-12)
    return body_x[0] / length, body_x[1] / length


@numba.njit(cache=True)
def _observe(position, velocity, attitude, target, max_speed, out) -> None:
    for i in range(position.shape[0]):
        body_x, body_z = _axes(attitude[i])
        c, s = _heading(body_x)
        offset = target[i] - position[i]
        scale = max(math.sqrt((offset * offset).sum()) / max_speed[i], 1.0)
        _to_local(c, s, offset[0] / scale, offset[1] / scale, offset[2] / scale, out[i, 0:3])
        _to_local(c, s, velocity[i, 0], velocity[i, 1], velocity[i, 2], out[i, 3:6])
        _to_local(c, s, body_z[0], body_z[1], body_z[2], out[i, 6:9])


@numba.njit(cache=True)
def _to_local(c, s, x, y, z, out) -> None:
    """A world vector into the local frame of heading (c, s) (a rotation about z), written to ``out`` [3]."""
    out[0] = c * x + s * y
    out[1] = c * y - s * x
    out[2] = z


@numba.njit(cache=True)
def _setpoint(command, velocity, attitude, hover_thrust, gravity, heading_gain, quaternion, thrust) -> None:
    for i in range(command.shape[0]):
        c, s = _heading(_axes(attitude[i])[0])
        world = np.array([c * command[i, 0] - s * command[i, 1], s * command[i, 0] + c * command[i, 1], command[i, 2]])
        hx, hy = c + heading_gain * velocity[i, 0], s + heading_gain * velocity[i, 1]
        length = math.sqrt(hx * hx + hy * hy)
        if length > 1e-3:
            c, s = hx / length, hy / length
        magnitude = math.sqrt((world * world).sum())
        z_body = world / max(magnitude, 1e-12)
        along = c * z_body[0] + s * z_body[1]
        x_body = np.array([z_body[2] * c, z_body[2] * s, -along])
        x_body = x_body / max(math.sqrt((x_body * x_body).sum()), 1e-12)
        y_body = np.cross(z_body, x_body)
        m = np.empty((3, 3))
        m[:, 0], m[:, 1], m[:, 2] = x_body, y_body, z_body
        quaternion[i] = _quaternion_of(m)
        thrust[i] = min(max(hover_thrust * magnitude / gravity, 0.0), 1.0)


@numba.njit(cache=True)
def _quaternion_of(m):
    """Unit quaternion (w, x, y, z), ``w >= 0``, of a rotation matrix (Shepperd's method: the candidate row with
    the largest diagonal term, best conditioned)."""
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    diagonal = (trace, m[0, 0], m[1, 1], m[2, 2])
    best = 0
    for k in range(1, 4):
        if diagonal[k] > diagonal[best]:
            best = k
    d21, d02, d10 = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
    s01, s02, s12 = m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1]
    if best == 0:
        q = np.array([1 + trace, d21, d02, d10])
    elif best == 1:
        q = np.array([d21, 1 + 2 * m[0, 0] - trace, s01, s02])
    elif best == 2:
        q = np.array([d02, s01, 1 + 2 * m[1, 1] - trace, s12])
    else:
        q = np.array([d10, s02, s12, 1 + 2 * m[2, 2] - trace])
    q = q / math.sqrt((q * q).sum())
    return -q if q[0] < 0 else q


def odometry_observation(position, velocity, attitude, target, max_speed) -> np.ndarray:
    """The policy's 9-d sensory vector [B, 9] from float32 [B, 3] / [B, 4] / [B] arrays: ``[v_tar, v, body z]`` in
    the local frame, ``v_tar = (target - p) / max(1, |target - p| / v_max)`` (paper eq. 2)."""
    out = np.empty((position.shape[0], 9), np.float32)
    _observe(position, velocity, attitude, target, max_speed, out)
    return out


def attitude_setpoint(command, velocity, attitude, hover_thrust: float, gravity: float, heading_gain: float):
    """(attitude quaternion [B, 4], normalised thrust [B]) for the local-frame thrust-acceleration ``command``
    [B, 3]: body z along the world-frame command, body x in the vertical plane of the heading turned toward the
    velocity as the simulator turns it (``normalise(h + gain v_xy)``), ``thrust = hover_thrust |a| / g`` in [0, 1]."""
    batch = command.shape[0]
    quaternion, thrust = np.empty((batch, 4), np.float32), np.empty(batch, np.float32)
    arrays = (np.asarray(a, np.float32) for a in (command, velocity, attitude))
    _setpoint(*arrays, float(hover_thrust), float(gravity), float(heading_gain), quaternion, thrust)
    return quaternion, thrust


# --------------------------------------------------------------------------------------------- validation
def read_manifest(directory: str | Path) -> dict:
    """The manifest of an export in ``directory``, checked: schema, every graph present, every SHA-256 matching."""
    directory = Path(directory)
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
    norm = np.sqrt((q * q).sum(-1))
    if (np.abs(norm - 1.0) > 1e-3).any():
        raise PolicyInputError(
            f"{name} must be unit quaternions (w, x, y, z), got norms from {norm.min():g} to {norm.max():g}"
        )
    return q / norm[:, None]
