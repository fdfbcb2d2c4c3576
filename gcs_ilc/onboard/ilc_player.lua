-- gcs-ilc onboard heading player for ArduCopter (protocol 1).
--
-- Plays one uploaded trial of headings on the vehicle's own clock, holding the hover
-- position captured at the start. The wire protocol is in docs/onboard-players.md:
--   upload : mission items MAV_CMD_DO_SEND_SCRIPT_MESSAGE (217); seq 1 is the header
--            (param1 65000, param2 samples, param3 sample time in ms, param4 trial id),
--            seq 2+j carries samples 3j..3j+2 in param2..param4 (degrees), param1 = j.
--   start  : SCR_USER1 set to the header's trial id (any other change aborts a trial).
--   reports: NAMED_VALUE_FLOAT ilc_ver (idle, 1 Hz), ilc_start, ilc_k (one per commanded
--            sample, stamped by the autopilot at send time), ilc_y (the AHRS yaw in radians
--            read just before commanding sample k, same stamp), ilc_done, ilc_stop, ilc_rej.
--   again  : SCR_USER2 changed to v >= 1 while idle re-sends the last trial's record from
--            sample (v - 1) % 65536: ilc_rs (trial id), ilc_t0h / ilc_t0l (t0 = h * 65536 + l
--            ms), ilc_n (samples flown), ilc_why (0 done, else the stop reason), then per
--            sample c<k> (command time - t0, ms) and y<k> (yaw, rad), then ilc_rse (trial id).
-- It never commands outside GUIDED and stops (holding the hover point) on any anomaly.

local VERSION = 1
local MODE_GUIDED = 4          -- ArduCopter/mode.h Mode::Number::GUIDED
local CMD_SCRIPT_MESSAGE = 217 -- MAV_CMD_DO_SEND_SCRIPT_MESSAGE
local HEADER_ID = 65000
local ITEMS_PER_RUN = 20       -- keeps one run far below SCR_VM_I_COUNT
local IDLE_MS = 100
local VERSION_EVERY_MS = 1000
local START_PARAM = "SCR_USER1"
local AGAIN_PARAM = "SCR_USER2"
local AGAIN_PER_RUN, AGAIN_EVERY_MS = 2, 20  -- 4 reports per 20 ms: ~6 kB/s on the link

-- reasons carried by ilc_rej / ilc_stop
local R_MODE, R_DISARMED, R_LANDED, R_NO_POS = 1, 2, 3, 4
local R_BAD_UPLOAD, R_ID, R_REFUSED, R_LATE, R_ABORT = 5, 6, 7, 8, 9
local REASON_TEXT = {
  [R_MODE] = "not GUIDED", [R_DISARMED] = "disarmed", [R_LANDED] = "not flying",
  [R_NO_POS] = "no position estimate", [R_BAD_UPLOAD] = "no valid upload",
  [R_ID] = "trial id differs from the upload", [R_REFUSED] = "setpoint refused",
  [R_LATE] = "missed a sample deadline", [R_ABORT] = "aborted by SCR_USER1",
}

local state = "idle"          -- idle | loading | running | again
local last_start_value = param:get(START_PARAM) or 0
local last_again_value = param:get(AGAIN_PARAM) or 0
local record = nil            -- the last trial: {id, t0, n, why, c = {}, y = {}}
local again = 0               -- next sample to re-send
local last_version_ms = -VERSION_EVERY_MS
local trial = nil             -- {id, n, ts_ms, headings, next_item}
local hover = nil             -- Vector3f, NED from the EKF origin (m)
local t0_ms, k = 0, 0

local function now_ms()
  return millis():toint()
end

local function say(severity, text)
  gcs:send_text(severity, "ILC: " .. text)
end

local function flight_problem()
  if vehicle:get_mode() ~= MODE_GUIDED then return R_MODE end
  if not arming:is_armed() then return R_DISARMED end
  if not vehicle:get_likely_flying() then return R_LANDED end
  return nil
end

-- hold where we are told to be: the hover point with the current heading, GUIDED only
local function hold()
  if hover ~= nil and vehicle:get_mode() == MODE_GUIDED and arming:is_armed() then
    vehicle:set_target_pos_NED(hover, true, math.deg(ahrs:get_yaw()), false, 0, false, false)
  end
end

local function refuse(reason)
  gcs:send_named_float("ilc_rej", reason)
  say(4, "refused: " .. REASON_TEXT[reason])
  state, trial = "idle", nil
end

local function stop(reason)
  hold()
  gcs:send_named_float("ilc_stop", reason)
  say(4, string.format("stopped at sample %d: %s", k, REASON_TEXT[reason]))
  if state == "running" and record ~= nil then record.n, record.why = k, reason end
  state, trial = "idle", nil
end

-- re-send part of the last trial's record; true when all of it went out
local function send_again()
  if again == -1 then
    gcs:send_named_float("ilc_rs", record.id)
    gcs:send_named_float("ilc_t0h", record.t0 // 65536)
    gcs:send_named_float("ilc_t0l", record.t0 % 65536)
    gcs:send_named_float("ilc_n", record.n)
    gcs:send_named_float("ilc_why", record.why)
    again = record.from
    return false
  end
  local last = math.min(record.n - 1, again + AGAIN_PER_RUN - 1)
  for j = again, last do
    gcs:send_named_float("c" .. j, record.c[j])
    gcs:send_named_float("y" .. j, record.y[j])
  end
  again = last + 1
  if again >= record.n then
    gcs:send_named_float("ilc_rse", record.id)
    return true
  end
  return false
end

local function read_header(id)
  if mission:num_commands() < 3 then return nil end
  local item = mission:get_item(1)
  if item == nil or item:command() ~= CMD_SCRIPT_MESSAGE or item:param1() ~= HEADER_ID then
    return nil
  end
  local n, ts_ms, trial_id = item:param2(), item:param3(), item:param4()
  if n < 1 or n ~= math.floor(n) or ts_ms < 1 or ts_ms ~= math.floor(ts_ms) then
    return nil
  end
  if mission:num_commands() ~= 2 + (n + 2) // 3 then return nil end
  -- an absolute yaw target in GUIDED is held for GUID_TIMEOUT only (ModeGuided ANGLE_RATE)
  local guid_timeout = param:get("GUID_TIMEOUT")
  if guid_timeout ~= nil and ts_ms >= guid_timeout * 1000 then return nil end
  if trial_id ~= id then return false end
  return {id = id, n = math.floor(n), ts_ms = math.floor(ts_ms), headings = {}, next_item = 0}
end

-- read a few data items per run; true when every sample is in
local function load_some()
  local last_item = (trial.n + 2) // 3 - 1
  local stop_item = math.min(last_item, trial.next_item + ITEMS_PER_RUN - 1)
  for j = trial.next_item, stop_item do
    local item = mission:get_item(2 + j)
    if item == nil or item:command() ~= CMD_SCRIPT_MESSAGE or item:param1() ~= j then
      return nil
    end
    local values = {item:param2(), item:param3(), item:param4()}
    for i = 1, 3 do
      local sample = 3 * j + i - 1
      if sample < trial.n then
        local h = values[i]
        if h ~= h or h == math.huge or h == -math.huge then return nil end
        trial.headings[sample] = h
      end
    end
  end
  trial.next_item = stop_item + 1
  return trial.next_item > last_item
end

local function begin_start(value)
  local problem = flight_problem()
  if problem then return refuse(problem) end
  local header = read_header(value)
  if header == nil then return refuse(R_BAD_UPLOAD) end
  if header == false then return refuse(R_ID) end
  trial, state = header, "loading"
end

local function command(sample)
  return vehicle:set_target_pos_NED(hover, true, trial.headings[sample], false, 0, false, false)
end

local function update()
  local value = param:get(START_PARAM) or 0
  local changed = value ~= last_start_value
  last_start_value = value
  local again_value = param:get(AGAIN_PARAM) or 0
  local again_asked = again_value ~= last_again_value and again_value >= 1
  last_again_value = again_value

  if state == "again" then
    if changed then state = "idle"
    elseif again_asked then
      -- asked again while a reply is under way (the ground gave up waiting for it): the new
      -- reply starts now from its first sample, rather than the ask being lost
      record.from = math.floor(again_value - 1) % 65536
      again = -1
      send_again()
      return update, AGAIN_EVERY_MS
    else
      if send_again() then state = "idle"; return update, IDLE_MS end
      return update, AGAIN_EVERY_MS
    end
  end

  if state == "idle" and not changed and again_asked and record ~= nil then
    record.from = math.floor(again_value - 1) % 65536
    again, state = -1, "again"
    send_again()
    return update, AGAIN_EVERY_MS
  end

  if state == "idle" then
    if changed and value > 0 then
      begin_start(value)
      changed = false
    end
    if state == "idle" then
      local now = now_ms()
      if now - last_version_ms >= VERSION_EVERY_MS then
        gcs:send_named_float("ilc_ver", VERSION)
        last_version_ms = now
      end
      return update, IDLE_MS
    end
  end

  if changed then
    if state == "running" then stop(R_ABORT) else refuse(R_ABORT) end
    return update, IDLE_MS
  end

  if state == "loading" then
    local problem = flight_problem()
    if problem then refuse(problem); return update, IDLE_MS end
    local done = load_some()
    if done == nil then refuse(R_BAD_UPLOAD); return update, IDLE_MS end
    if not done then return update, 0 end
    hover = ahrs:get_relative_position_NED_origin()
    if hover == nil then refuse(R_NO_POS); return update, IDLE_MS end
    t0_ms, k, state = now_ms(), 0, "running"
    record = {id = trial.id, t0 = t0_ms, n = 0, why = 0, c = {}, y = {}}
    gcs:send_named_float("ilc_start", trial.id)
  end

  -- running: sample k is due at t0 + k * Ts on the autopilot clock (never re-based)
  local problem = flight_problem()
  if problem then stop(problem); return update, IDLE_MS end
  local now = now_ms()
  local late = now - (t0_ms + k * trial.ts_ms)
  -- half a sample late or more: the vehicle would fly the previous heading longer than this
  -- one within the sample's interval, not the commanded sequence (the companion's rule)
  if 2 * late >= trial.ts_ms then
    stop(R_LATE); return update, IDLE_MS
  end
  if late >= 0 then
    local yaw = ahrs:get_yaw()
    if not command(k) then stop(R_REFUSED); return update, IDLE_MS end
    gcs:send_named_float("ilc_k", k)
    -- the ground judges ilc_k's stamp, taken at its send, after `now`: judged again here, a
    -- trial the script flies to its end is never one the ground refuses as late
    if 2 * (now_ms() - (t0_ms + k * trial.ts_ms)) >= trial.ts_ms then
      stop(R_LATE); return update, IDLE_MS
    end
    gcs:send_named_float("ilc_y", yaw)
    record.c[k], record.y[k] = now - t0_ms, yaw
    k = k + 1
    record.n = k
    if k >= trial.n then
      gcs:send_named_float("ilc_done", trial.id)
      say(6, string.format("trial %d done, %d samples", trial.id, trial.n))
      state, trial = "idle", nil
      return update, IDLE_MS
    end
  end
  local wait = t0_ms + k * trial.ts_ms - now_ms()
  if wait < 0 then wait = 0 end
  return update, wait
end

gcs:send_text(6, string.format("ILC: player %d ready", VERSION))
return update, IDLE_MS
