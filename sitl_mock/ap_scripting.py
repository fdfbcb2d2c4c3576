"""An emulation of the subset of ArduPilot's Lua scripting API that gcs-ilc's onboard player uses.

A real Lua interpreter (lupa, Lua 5.3 as ArduPilot embeds) runs the script file unchanged; the
bindings below have the semantics the firmware gives them (sources in docs/onboard-players.md):

- scheduling (``lua_scripts::run`` / ``run_next_script``): the chunk and every update return
  ``(function, delay_ms)``; the next run is due at ``millis64()`` *after* the run plus the delay,
  truncated to whole ms; a run is started when the clock has reached it; any other return
  count or type removes the script. Each run may execute at most ``SCR_VM_I_COUNT`` (10 000)
  VM instructions, else the script is removed ("exceeded time limit").
- ``millis()`` is the vehicle clock (a uint32 value with ``toint``/``tofloat``).
- ``vehicle:set_target_pos_NED`` returns false unless the mode is GUIDED
  (``Copter::set_target_pos_NED``, ``flightmode->in_guided_mode()``).
- ``gcs:send_named_float`` stamps NAMED_VALUE_FLOAT with ``millis()`` at the call and keeps
  at most 10 name characters (``GCS::send_named_float``).
- mission items keep what ``AP_Mission`` stores: for MAV_CMD_DO_SEND_SCRIPT_MESSAGE param1 as a
  uint16 and param2..param4 as float32 (``mavlink_int_to_mission_cmd``,
  ``mission_cmd_to_mavlink_int``).

Nothing here imports gcs_ilc; the vehicle state is plain attributes a caller (a test or the
mock's ardupilot personality) sets and reads.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

MODE_GUIDED = 4  # ArduCopter/mode.h
CMD_DO_SEND_SCRIPT_MESSAGE = 217
VM_I_COUNT = 10_000  # SCR_VM_I_COUNT default, AP_Scripting.cpp
MAX_RUNS_PER_MS = 10_000  # a script returning delay 0 forever would hang the emulation


def f32(value: float) -> float:
    """The float32 the firmware keeps for a float field."""
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


@dataclass
class StoredItem:
    """One mission command as AP_Mission gives it back (mission_cmd_to_mavlink_int)."""

    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    frame: int = 0


def store_item(command: int, param1=0.0, param2=0.0, param3=0.0, param4=0.0, x=0, y=0, z=0.0):
    """What AP_Mission keeps of an uploaded MISSION_ITEM_INT (only the commands used here)."""
    if command == CMD_DO_SEND_SCRIPT_MESSAGE:
        # cmd.p1 (uint16) = param1; content.scripting.p1..p3 (float) = param2..param4
        p1 = int(param1) if 0 <= param1 < 65536 else 0  # C++ float->uint16 (out of range: UB)
        return StoredItem(command, float(p1), f32(param2), f32(param3), f32(param4))
    if command == 16:  # NAV_WAYPOINT, used for home at seq 0: location kept, int32 lat/lon
        return StoredItem(command, 0.0, 0.0, 0.0, 0.0, int(x), int(y), f32(z))
    raise ValueError(f"the emulation stores only commands 16 and 217, got {command}")


@dataclass
class ScriptVehicle:
    """The vehicle state the bindings read and write (vehicle clock in ms)."""

    time_ms: int = 0
    mode: int = MODE_GUIDED
    armed: bool = True
    flying: bool = True
    position_ned_m: tuple[float, float, float] | None = (0.0, 0.0, -10.0)
    yaw_deg: float = 0.0
    params: dict[str, float] = field(
        default_factory=lambda: {f"SCR_USER{i}": 0.0 for i in range(1, 7)} | {"GUID_TIMEOUT": 3.0}
    )
    mission: list[StoredItem] = field(default_factory=lambda: [StoredItem(16)])
    named_floats: list[tuple[int, str, float]] = field(default_factory=list)
    texts: list[tuple[int, int, str]] = field(default_factory=list)
    # accepted set_target_pos_NED calls: (time_ms, (n, e, d), yaw_deg)
    targets: list[tuple[int, tuple[float, float, float], float]] = field(default_factory=list)
    refused_targets: int = 0
    on_target: object = None  # callable(time_ms, pos_ned, yaw_deg) or None

    def upload(self, items: list[dict]) -> None:
        """A mission upload: items after home (seq 1..), each a MISSION_ITEM_INT field dict."""
        self.mission = [self.mission[0]] + [store_item(**item) for item in items]


class ScriptError(RuntimeError):
    """The firmware would remove the script (error, bad return, instruction limit)."""


_PRELUDE = r"""
local VM_I_COUNT = ...
-- vehicle state, written by Python between runs; events, read by Python after each run.
-- (No Python call happens inside a run: the bindings only read S and append to OUT.)
local S = {time = 0, mode = 0, armed = false, flying = false, has_pos = false,
           n = 0.0, e = 0.0, d = 0.0, yaw = 0.0, params = {}, mission = {}}
local OUT = {}
local function emit(...) OUT[#OUT + 1] = table.pack(...) end
local E = {}
for _, name in ipairs({"assert", "error", "ipairs", "next", "pairs", "pcall", "select",
                       "tonumber", "tostring", "type", "rawequal", "rawget", "rawset",
                       "rawlen", "setmetatable", "getmetatable"}) do
  E[name] = _G[name]
end
E.math, E.string, E.table = math, string, table

local GUIDED = 4
local function check(cond, what) if not cond then error(what, 3) end end
local function argc(n, expected, name)
  check(n == expected, string.format("%s: expected %d arguments, got %d", name, expected, n))
end

-- uint32_t_ud: only what the docs list for it here (toint, tofloat)
local U32 = {}
U32.__index = U32
function U32:toint() return self.v end
function U32:tofloat() return self.v + 0.0 end
U32.__name = "uint32_t_ud"
function E.millis(...)
  argc(select("#", ...), 0, "millis")
  return setmetatable({v = S.time}, U32)
end

-- Vector3f_ud
local V3 = {}
V3.__index = V3
V3.__name = "Vector3f_ud"
for _, axis in ipairs({"x", "y", "z"}) do
  V3[axis] = function(self, value)
    if value == nil then return self["_" .. axis] end
    check(type(value) == "number", "Vector3f: number expected")
    self["_" .. axis] = value
  end
end
function E.Vector3f() return setmetatable({_x = 0.0, _y = 0.0, _z = 0.0}, V3) end
local function is_v3(v) return getmetatable(v) == V3 end

local function singleton(name) local t = {}; E[name] = t; return t end
local function method(obj, name, n, fn)
  obj[name] = function(self, ...)
    check(self == obj, name .. ": call with ':'")
    argc(select("#", ...), n, name)
    return fn(...)
  end
end

local param = singleton("param")
method(param, "get", 1, function(name)
  check(type(name) == "string", "param:get: string expected")
  return S.params[name]
end)

local vehicle = singleton("vehicle")
method(vehicle, "get_mode", 0, function() return S.mode end)
method(vehicle, "get_likely_flying", 0, function() return S.flying end)
method(vehicle, "set_target_pos_NED", 7, function(pos, use_yaw, yaw, use_rate, rate, rel, terr)
  check(is_v3(pos), "set_target_pos_NED: Vector3f expected")
  check(type(use_yaw) == "boolean" and type(use_rate) == "boolean" and type(rel) == "boolean"
        and type(terr) == "boolean", "set_target_pos_NED: boolean expected")
  check(type(yaw) == "number" and type(rate) == "number", "set_target_pos_NED: number expected")
  check(use_yaw and not use_rate and not rel and not terr,
        "the emulation models absolute yaw targets only")
  if S.mode ~= GUIDED then emit("refused"); return false end
  emit("target", pos:x(), pos:y(), pos:z(), yaw)
  return true
end)

local arming = singleton("arming")
method(arming, "is_armed", 0, function() return S.armed end)

local ahrs = singleton("ahrs")
method(ahrs, "get_yaw", 0, function() return S.yaw end)
method(ahrs, "get_relative_position_NED_origin", 0, function()
  if not S.has_pos then return nil end
  local v = E.Vector3f(); v:x(S.n); v:y(S.e); v:z(S.d)
  return v
end)

local gcs = singleton("gcs")
method(gcs, "send_named_float", 2, function(name, value)
  check(type(name) == "string" and type(value) == "number", "send_named_float: bad argument")
  emit("named_float", S.time, string.sub(name, 1, 10), value)
end)
method(gcs, "send_text", 2, function(severity, text)
  check(math.type(severity) == "integer" and type(text) == "string", "send_text: bad argument")
  emit("text", S.time, severity, string.sub(text, 1, 50))
end)

-- mavlink_mission_item_int_t_ud: getters of the fields AP_Mission gives back
local ITEM = {}
ITEM.__index = ITEM
for _, f in ipairs({"command", "param1", "param2", "param3", "param4", "x", "y", "z",
                    "seq", "frame"}) do
  ITEM[f] = function(self) return self["_" .. f] end
end
local mission = singleton("mission")
method(mission, "num_commands", 0, function() return #S.mission end)
method(mission, "get_item", 1, function(index)
  check(math.type(index) == "integer", "mission:get_item: integer expected")
  local it = S.mission[index + 1]
  if it == nil then return nil end
  local c, p1, p2, p3, p4, x, y, z, fr = table.unpack(it, 1, 9)
  return setmetatable({_command = math.tointeger(c), _param1 = p1, _param2 = p2, _param3 = p3,
                       _param4 = p4, _x = math.tointeger(x), _y = math.tointeger(y), _z = z,
                       _seq = index, _frame = math.tointeger(fr)}, ITEM)
end)

local current = nil  -- the function the script returned last

local function over_budget() error("exceeded time limit", 2) end

local function limited(fn)
  -- the firmware's instruction budget per run: the count hook is armed for the whole run;
  -- the outer pcall also catches it firing outside the script's own frames
  local ok, status, value = pcall(function()
    debug.sethook(over_budget, "", VM_I_COUNT)
    local r = table.pack(pcall(fn))
    debug.sethook()
    if not r[1] then return "error", tostring(r[2]) end
    if r.n - 1 ~= 2 then
      return "error", string.format("returned bad result count (%d)", r.n - 1)
    end
    if type(r[2]) ~= "function" then return "error", "did not return a function" end
    if type(r[3]) ~= "number" then return "error", "did not return a number" end
    current = r[2]
    return "ok", r[3]
  end)
  debug.sethook()  -- the count restarted when it fired: it cannot fire again before this
  if not ok then return "error", tostring(status) end
  return status, value
end

local function load_script(source, name)
  local chunk, err = load(source, "@" .. name, "t", E)
  if chunk == nil then return "error", err end
  return limited(chunk)
end

local function run() return limited(current) end

local function set_state(time, mode, armed, flying, has_pos, n, e, d, yaw)
  S.time, S.mode, S.armed, S.flying, S.has_pos = time, mode, armed, flying, has_pos
  S.n, S.e, S.d, S.yaw = n, e, d, yaw
end
local function set_param(name, value) S.params[name] = value end
local function set_mission_item(i, c, p1, p2, p3, p4, x, y, z, fr)
  S.mission[i + 1] = {c, p1, p2, p3, p4, x, y, z, fr}
end
local function set_mission_count(n)
  for i = #S.mission, n + 1, -1 do S.mission[i] = nil end
end
local function event_count() return #OUT end
local function event(i) return table.unpack(OUT[i], 1, OUT[i].n) end
local function clear_events() OUT = {} end
return load_script, run, set_state, set_param, set_mission_item, set_mission_count,
       event_count, event, clear_events
"""


class LuaScript:
    """One script as ArduPilot's scheduler runs it, against a ScriptVehicle."""

    def __init__(self, path: Path | str, vehicle: ScriptVehicle, lua: str = "5.3"):
        import importlib

        lupa = importlib.import_module("lupa.lua53" if lua == "5.3" else "lupa.lua54")
        self.vehicle = vehicle
        self.path = Path(path)
        self.runs = 0
        self._lua = lupa.LuaRuntime(unpack_returned_tuples=True, register_eval=False)
        (
            self._load,
            self._run,
            self._set_state,
            self._set_param,
            self._set_item,
            self._set_count,
            self._event_count,
            self._event,
            self._clear,
        ) = self._lua.execute(_PRELUDE, VM_I_COUNT)
        self._mission_seen: list[StoredItem] | None = None
        self._params_seen: dict[str, float] = {}
        self.next_run_ms = None
        self._sync()
        self._finish(*self._load(self.path.read_text(), self.path.name))

    def _sync(self) -> None:
        v = self.vehicle
        pos = v.position_ned_m
        n, e, d = (f32(c) for c in pos) if pos is not None else (0.0, 0.0, 0.0)
        yaw = math.radians(_wrap180(v.yaw_deg))
        self._set_state(
            v.time_ms % (1 << 32),
            int(v.mode),
            bool(v.armed),
            bool(v.flying),
            pos is not None,
            n,
            e,
            d,
            yaw,
        )
        for name, value in v.params.items():
            if self._params_seen.get(name) != value:  # a call into Lua only for a change
                self._set_param(name, float(value))
                self._params_seen[name] = value
        if self._mission_seen != v.mission:
            for i, it in enumerate(v.mission):
                self._set_item(
                    i,
                    it.command,
                    it.param1,
                    it.param2,
                    it.param3,
                    it.param4,
                    it.x,
                    it.y,
                    it.z,
                    it.frame,
                )
            self._set_count(len(v.mission))
            self._mission_seen = list(v.mission)

    def _finish(self, status: str, value) -> None:
        self._drain()
        if status != "ok":
            self.next_run_ms = None
            raise ScriptError(f"{self.path.name}: {value}")
        if value < 0 or not math.isfinite(value):
            # (uint64_t) of a negative double is undefined in the firmware: never rely on it
            self.next_run_ms = None
            raise ScriptError(f"{self.path.name}: returned a negative delay {value}")
        self.next_run_ms = self.vehicle.time_ms + int(value)

    def _drain(self) -> None:
        v = self.vehicle
        for i in range(1, self._event_count() + 1):
            got = self._event(i)
            kind, *rest = got if isinstance(got, tuple) else (got,)
            if kind == "named_float":
                t, name, value = rest
                v.named_floats.append((int(t), name, f32(value)))
            elif kind == "text":
                t, severity, text = rest
                v.texts.append((int(t), int(severity), text))
            elif kind == "refused":
                v.refused_targets += 1
            elif kind == "target":
                n, e, d, yaw = rest
                pos, yaw = (f32(n), f32(e), f32(d)), f32(yaw)
                v.targets.append((v.time_ms, pos, yaw))
                if v.on_target is not None:
                    v.on_target(v.time_ms, pos, yaw)
        self._clear()

    def run_due(self) -> int:
        """Run the script while it is due at the vehicle's current time; returns the run count."""
        count = 0
        while self.next_run_ms is not None and self.vehicle.time_ms >= self.next_run_ms:
            count += 1
            if count > MAX_RUNS_PER_MS:
                raise ScriptError(f"{self.path.name}: ran {count} times in one ms")
            self.runs += 1
            self._sync()
            self._finish(*self._run())
        return count

    def advance_to(self, time_ms: int) -> None:
        """Move the vehicle clock to time_ms, running the script at every due time on the way."""
        while self.next_run_ms is not None and self.next_run_ms <= time_ms:
            self.vehicle.time_ms = max(self.vehicle.time_ms, self.next_run_ms)
            self.run_due()
        self.vehicle.time_ms = max(self.vehicle.time_ms, time_ms)


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


class PersonalityScript:
    """A LuaScript run inside the mock's ``ardupilot`` personality (``--lua-script FILE``).

    ``tick()`` is called by the personality at the script's due millisecond of the vehicle
    clock (AP_Scripting's thread sleeps until a script is due, apart from the main loop): it
    copies the vehicle's state
    (vehicle clock, mode, armed, flying, local position, heading, SCR_USER1..6, the stored
    mission as ``format_item`` gives it back) into the emulation, runs the script when due, and
    applies its effects: an accepted ``set_target_pos_NED`` becomes the personality's GUIDED
    position + yaw target (as ``ModeGuided`` would), NAMED_VALUE_FLOAT and STATUSTEXT go out
    on the link. The heading it reads is the state of the last 400 Hz tick (as AHRS).
    """

    def __init__(self, path: Path | str, autopilot):
        self.ap = autopilot
        self.vehicle = ScriptVehicle(on_target=self._target)
        self._mission_ref = None
        self._copy_state()
        self.script = LuaScript(path, self.vehicle)
        self._flush()

    def _copy_state(self) -> None:
        ap, v = self.ap, self.vehicle
        v.time_ms = ap.t_us // 1000
        v.mode, v.armed, v.flying = ap.mode, ap.armed, ap.flying
        v.position_ned_m = tuple(ap.loop.position)
        v.yaw_deg = ap.path.heading_deg
        for name in v.params:
            if name in ap.params:
                v.params[name] = float(ap.param(name))

    def _copy_mission(self) -> None:
        if self.ap.mission is self._mission_ref:
            return  # an upload replaces the list: the same list is the same mission
        self._mission_ref = self.ap.mission
        items = []
        for seq in range(self.ap.mission_count()):
            it = self.ap.format_item(seq)
            items.append(
                StoredItem(
                    it["command"], it["param1"], it["param2"], it["param3"], it["param4"],
                    it["x"], it["y"], it["z"], it["frame"],
                )
            )  # fmt: skip
        self.vehicle.mission = items

    def tick(self) -> None:
        if self.script.next_run_ms is None or self.ap.t_us // 1000 < self.script.next_run_ms:
            return
        self._copy_state()
        self._copy_mission()
        self.script.run_due()
        self._flush()

    def _target(self, time_ms, pos, yaw_deg) -> None:
        ap = self.ap
        ap._store_setpoint(list(pos), None, math.radians(yaw_deg))
        ap.guided_update_us = ap.t_us
        ap.guided_takeoff = False
        ap.takeoff_z = None  # a new destination ends the takeoff submode

    def _flush(self) -> None:
        v, ap = self.vehicle, self.ap
        for t, name, value in v.named_floats:
            ap.send(ap.mav.named_value_float_encode(t, name.encode(), value))
        for _, severity, text in v.texts:
            ap.text(severity, text)
        v.named_floats.clear()
        v.texts.clear()
