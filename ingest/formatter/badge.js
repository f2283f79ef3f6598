// Smart Badge payload formatter, protocol v1, for The Things Stack and ChirpStack v4.
//
// Paste this file as the device's (or application's) JavaScript payload formatter. It follows
// the network servers' conventions:
//   decodeUplink({bytes, fPort})   -> {data} or {errors: [...]}
//   encodeDownlink({data})         -> {bytes, fPort: 2} or {errors: [...]}
//   decodeDownlink({bytes, fPort}) -> {data: {commands}} (+ warnings) or {errors: [...]}
// `data` of an uplink has the shape of the protocol's test vectors ("decoded" in vectors.json);
// error texts are those of the backend's Python decoder (ingest/codec.py), and a test runs this
// file under node against all vectors and compares it with the Python codec on random input.
//
// Plain ES5 (no let/const, arrow functions or modules): The Things Stack's JavaScript engine and
// ChirpStack's goja both run it. The backend decodes the raw payload itself; this formatter
// only makes the payload readable in the network servers' consoles and integrations.

var PROTOCOL_VERSION = 1;
var UPLINK_F_PORT = 1;
var DOWNLINK_F_PORT = 2;
var FLAG_GNSS = 0x01;
var FLAG_PANIC = 0x02;
var FLAG_STATUS = 0x04;
var FLAG_FIX_FAILED = 0x08;
var COURSE_UNAVAILABLE = 0xffff;
var CACC_UNAVAILABLE = 0xff;
var BATTERY_UNKNOWN = 0xff;
var MAX_COURSE_RAW = 35999;
var MAX_LAT_RAW = 900000000;
var MAX_LON_RAW = 1800000000;
var ALERT_CODES = { 1: true, 2: true, 3: true, 4: true };
var COMMAND_ARGUMENT_SIZE = { 1: 2, 2: 0, 3: 2, 4: 1 };

function u8(bytes, i) {
  return bytes[i] & 0xff;
}

function u16(bytes, i) {
  return ((bytes[i] & 0xff) << 8) | (bytes[i + 1] & 0xff);
}

function i16(bytes, i) {
  var value = u16(bytes, i);
  return value >= 0x8000 ? value - 0x10000 : value;
}

function u32(bytes, i) {
  // multiplication instead of << 24, which would overflow into the sign bit
  return (bytes[i] & 0xff) * 0x1000000 + (((bytes[i + 1] & 0xff) << 16) | ((bytes[i + 2] & 0xff) << 8) | (bytes[i + 3] & 0xff));
}

function i32(bytes, i) {
  var value = u32(bytes, i);
  return value >= 0x80000000 ? value - 0x100000000 : value;
}

function i8(bytes, i) {
  var value = u8(bytes, i);
  return value >= 0x80 ? value - 0x100 : value;
}

function pad(text, width) {
  while (text.length < width) {
    text = '0' + text;
  }
  return text;
}

// 1e-7-degree fixed point as exact decimal text (same as the Python decoder's messages).
function degreesText(raw) {
  var sign = raw < 0 ? '-' : '';
  var magnitude = Math.abs(raw);
  var whole = Math.floor(magnitude / 10000000);
  var fraction = magnitude - whole * 10000000;
  return sign + whole + '.' + pad(String(fraction), 7);
}

function DecodeError(message) {
  this.message = message;
}

// Decode one fPort-1 payload to the vector shape; throws DecodeError naming the broken rule.
function decodeBadgeUplink(bytes) {
  var length = bytes.length;
  if (length < 6) {
    throw new DecodeError('payload shorter than the 6-byte header (' + length + ' bytes)');
  }
  var header = u8(bytes, 0);
  var version = header >> 4;
  if (version !== PROTOCOL_VERSION) {
    throw new DecodeError('unsupported version ' + version + ' (expected ' + PROTOCOL_VERSION + ')');
  }
  var t0 = u32(bytes, 1);
  var nSeg = u8(bytes, 5);
  var expected = 6 + 7 * nSeg + (header & FLAG_GNSS ? 17 : 0) + (header & FLAG_STATUS ? 3 : 0);
  if (length !== expected) {
    throw new DecodeError('length ' + length + ' does not match header (expected ' + expected + ')');
  }
  var offset = 6;
  var segments = [];
  for (var index = 0; index < nSeg; index++) {
    var durationRaw = u16(bytes, offset + 1);
    if (durationRaw === 0) {
      throw new DecodeError('segment duration 0 (segment ' + index + ')');
    }
    segments.push({
      steps: u8(bytes, offset),
      duration_s: durationRaw / 10,
      amplitude_ms2: u16(bytes, offset + 3) / 100,
      dheading_deg: i16(bytes, offset + 5) / 100
    });
    offset += 7;
  }
  var fix = null;
  if (header & FLAG_GNSS) {
    var latRaw = i32(bytes, offset + 2);
    var lonRaw = i32(bytes, offset + 6);
    if (Math.abs(latRaw) > MAX_LAT_RAW || Math.abs(lonRaw) > MAX_LON_RAW) {
      throw new DecodeError(
        'latitude/longitude out of range (' + degreesText(latRaw) + ', ' + degreesText(lonRaw) + ')'
      );
    }
    var courseRaw = u16(bytes, offset + 14);
    if (courseRaw > MAX_COURSE_RAW && courseRaw !== COURSE_UNAVAILABLE) {
      throw new DecodeError(
        'course ' + courseRaw + ' out of range (0..' + MAX_COURSE_RAW + ', or 0xFFFF = unavailable)'
      );
    }
    var caccRaw = u8(bytes, offset + 16);
    fix = {
      offset_s: u16(bytes, offset) / 10,
      lat: latRaw / 1e7,
      lon: lonRaw / 1e7,
      alt_m: i16(bytes, offset + 10),
      hacc_m: u16(bytes, offset + 12) / 100,
      course_deg: courseRaw === COURSE_UNAVAILABLE ? null : courseRaw / 100,
      cacc_deg: caccRaw === CACC_UNAVAILABLE ? null : caccRaw
    };
    offset += 17;
  }
  var status = null;
  if (header & FLAG_STATUS) {
    var batteryRaw = u8(bytes, offset);
    if (batteryRaw > 100 && batteryRaw !== BATTERY_UNKNOWN) {
      throw new DecodeError('battery ' + batteryRaw + ' out of range (0..100 %, or 0xFF = unknown)');
    }
    status = {
      battery_pct: batteryRaw === BATTERY_UNKNOWN ? null : batteryRaw,
      firmware: u8(bytes, offset + 1),
      temperature_c: i8(bytes, offset + 2)
    };
    offset += 3;
  }
  return {
    version: version,
    t0: t0,
    panic: (header & FLAG_PANIC) !== 0,
    fix_failed: (header & FLAG_FIX_FAILED) !== 0,
    segments: segments,
    fix: fix,
    status: status
  };
}

function decodeUplink(input) {
  if (input.fPort !== undefined && input.fPort !== null && input.fPort !== UPLINK_F_PORT) {
    return { errors: ['unexpected fPort ' + input.fPort + ' (badge uplinks use fPort 1)'] };
  }
  try {
    return { data: decodeBadgeUplink(input.bytes || []) };
  } catch (error) {
    if (error instanceof DecodeError) {
      return { errors: [error.message] };
    }
    throw error;
  }
}

function isInteger(value) {
  return typeof value === 'number' && isFinite(value) && Math.floor(value) === value;
}

function checkSeconds(command, index) {
  var seconds = command.seconds;
  if (!isInteger(seconds)) {
    return 'command ' + index + ' ' + command.cmd + ' seconds must be an integer';
  }
  if (seconds < 0 || seconds > 0xffff) {
    return 'command ' + index + ' ' + command.cmd + ' seconds ' + seconds + ' out of range (0..65535)';
  }
  return null;
}

// input.data = {commands: [{cmd: "gnss_interval", seconds: 240}, {cmd: "fix_now"}, ...]}
function encodeDownlink(input) {
  var commands = input && input.data ? input.data.commands : undefined;
  if (!commands || typeof commands.length !== 'number' || typeof commands === 'string') {
    return { errors: ['data.commands must be a list of commands'] };
  }
  if (commands.length === 0) {
    return { errors: ['a downlink needs at least one command'] };
  }
  var bytes = [];
  for (var index = 0; index < commands.length; index++) {
    var command = commands[index];
    var problem = null;
    if (!command || typeof command !== 'object') {
      return { errors: ['command ' + index + ' must be an object'] };
    }
    if (command.cmd === 'gnss_interval' || command.cmd === 'uplink_interval') {
      problem = checkSeconds(command, index);
      if (problem !== null) {
        return { errors: [problem] };
      }
      bytes.push(command.cmd === 'gnss_interval' ? 0x01 : 0x03, (command.seconds >> 8) & 0xff, command.seconds & 0xff);
    } else if (command.cmd === 'fix_now') {
      bytes.push(0x02);
    } else if (command.cmd === 'alert') {
      if (!isInteger(command.code) || !ALERT_CODES[command.code]) {
        return { errors: ['command ' + index + ' alert code ' + command.code + ' unknown (1..4)'] };
      }
      bytes.push(0x04, command.code);
    } else {
      return { errors: ['command ' + index + ': unknown command ' + JSON.stringify(command.cmd)] };
    }
  }
  return { bytes: bytes, fPort: DOWNLINK_F_PORT };
}

function hex2(value) {
  return pad(value.toString(16), 2);
}

// The commands as the badge reads them: it stops at the first unknown (or truncated) command.
function decodeDownlink(input) {
  if (input.fPort !== undefined && input.fPort !== null && input.fPort !== DOWNLINK_F_PORT) {
    return { errors: ['unexpected fPort ' + input.fPort + ' (badge downlinks use fPort 2)'] };
  }
  var bytes = input.bytes || [];
  var commands = [];
  var warnings = [];
  var position = 0;
  while (position < bytes.length) {
    var commandByte = u8(bytes, position);
    var size = COMMAND_ARGUMENT_SIZE[commandByte];
    if (size === undefined) {
      warnings.push(
        'unknown command 0x' + hex2(commandByte) + ' at byte ' + position +
          ': the badge ignores the downlink from there on'
      );
      break;
    }
    if (position + 1 + size > bytes.length) {
      warnings.push(
        'command 0x' + hex2(commandByte) + ' at byte ' + position + ' truncated (needs ' + size +
          ' argument bytes, ' + (bytes.length - position - 1) + ' left): the badge ignores the downlink from there on'
      );
      break;
    }
    if (commandByte === 0x01) {
      commands.push({ cmd: 'gnss_interval', seconds: u16(bytes, position + 1) });
    } else if (commandByte === 0x02) {
      commands.push({ cmd: 'fix_now' });
    } else if (commandByte === 0x03) {
      commands.push({ cmd: 'uplink_interval', seconds: u16(bytes, position + 1) });
    } else {
      var code = u8(bytes, position + 1);
      if (!ALERT_CODES[code]) {
        warnings.push('alert code ' + code + ' at byte ' + position + ' unknown to the backend');
      }
      commands.push({ cmd: 'alert', code: code });
    }
    position += 1 + size;
  }
  var result = { data: { commands: commands } };
  if (warnings.length > 0) {
    result.warnings = warnings;
  }
  return result;
}
