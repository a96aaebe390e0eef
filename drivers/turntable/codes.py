"""GRBL 1.1 ``error:N`` and ``ALARM:N`` codes, with their official names and messages.

Each code maps to a :class:`Code` holding the short v1.0 name (what GRBL 1.0 and earlier printed
in place of the number, e.g. ``"G-code lock"``) and the message the GRBL 1.1 documentation gives for
it (``doc/markdown/interface.md`` and ``doc/csv/*_codes_en_US.csv`` of gnea/grbl; error 17 and 38
and alarm 10 come from the 1.1f-1.1h CSV and sources, which the interface table predates).

These tables are pure data: both the driver (to name what the controller says) and the simulated
firmware (to say it) read them.
"""

from __future__ import annotations

from typing import NamedTuple


class Code(NamedTuple):
    """One GRBL error or alarm code: ``short`` is the v1.0 name, ``message`` the 1.1 description."""

    short: str
    message: str


ERRORS: dict[int, Code] = {
    1: Code("Expected command letter", "G-code words consist of a letter and a value. Letter was not found."),
    2: Code("Bad number format", "Numeric value format is not valid or missing an expected value."),
    3: Code("Invalid statement", "Grbl '$' system command was not recognized or supported."),
    4: Code("Value < 0", "Negative value received for an expected positive value."),
    5: Code("Setting disabled", "Homing cycle is not enabled via settings."),
    6: Code("Value < 3 usec", "Minimum step pulse time must be greater than 3usec."),
    7: Code("EEPROM read fail. Using defaults", "EEPROM read failed. Reset and restored to default values."),
    8: Code("Not idle", "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation during a job."),
    9: Code("G-code lock", "G-code locked out during alarm or jog state"),
    10: Code("Homing not enabled", "Soft limits cannot be enabled without homing also enabled."),
    11: Code("Line overflow", "Max characters per line exceeded. Line was not processed and executed."),
    12: Code("Step rate > 30kHz", "Grbl '$' setting value exceeds the maximum step rate supported."),
    13: Code("Check Door", "Safety door detected as opened and door state initiated."),
    14: Code("Line length exceeded", "Build info or startup line exceeded EEPROM line length limit."),
    15: Code("Travel exceeded", "Jog target exceeds machine travel. Command ignored."),
    16: Code("Invalid jog command", "Jog command with no '=' or contains prohibited g-code."),
    17: Code("Setting disabled", "Laser mode requires PWM output."),
    20: Code("Unsupported command", "Unsupported or invalid g-code command found in block."),
    21: Code("Modal group violation", "More than one g-code command from same modal group found in block."),
    22: Code("Undefined feed rate", "Feed rate has not yet been set or is undefined."),
    23: Code("Invalid gcode ID:23", "G-code command in block requires an integer value."),
    24: Code(
        "Invalid gcode ID:24",
        "Two G-code commands that both require the use of the XYZ axis words were detected in the block.",
    ),
    25: Code("Invalid gcode ID:25", "A G-code word was repeated in the block."),
    26: Code(
        "Invalid gcode ID:26",
        "A G-code command implicitly or explicitly requires XYZ axis words in the block, but none were detected.",
    ),
    27: Code("Invalid gcode ID:27", "N line number value is not within the valid range of 1 - 9,999,999."),
    28: Code(
        "Invalid gcode ID:28", "A G-code command was sent, but is missing some required P or L value words in the line."
    ),
    29: Code(
        "Invalid gcode ID:29",
        "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are not supported.",
    ),
    30: Code(
        "Invalid gcode ID:30",
        "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be active. A different motion was active.",
    ),
    31: Code("Invalid gcode ID:31", "There are unused axis words in the block and G80 motion mode cancel is active."),
    32: Code(
        "Invalid gcode ID:32",
        "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected plane to trace the arc.",
    ),
    33: Code(
        "Invalid gcode ID:33",
        "The motion command has an invalid target. G2, G3, and G38.2 generates this error, if the arc is impossible to generate or if the probe target is the current position.",
    ),
    34: Code(
        "Invalid gcode ID:34",
        "A G2 or G3 arc, traced with the radius definition, had a mathematical error when computing the arc geometry. Try either breaking up the arc into semi-circles or quadrants, or redefine them with the arc offset definition.",
    ),
    35: Code(
        "Invalid gcode ID:35",
        "A G2 or G3 arc, traced with the offset definition, is missing the IJK offset word in the selected plane to trace the arc.",
    ),
    36: Code(
        "Invalid gcode ID:36", "There are unused, leftover G-code words that aren't used by any command in the block."
    ),
    37: Code(
        "Invalid gcode ID:37",
        "The G43.1 dynamic tool length offset command cannot apply an offset to an axis other than its configured axis. The Grbl default axis is the Z-axis.",
    ),
    38: Code("Invalid gcode ID:38", "Tool number greater than max supported value."),
}

ALARMS: dict[int, Code] = {
    1: Code(
        "Hard limit",
        "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt. Re-homing is highly recommended.",
    ),
    2: Code(
        "Soft limit",
        "G-code motion target exceeds machine travel. Machine position safely retained. Alarm may be unlocked.",
    ),
    3: Code(
        "Abort during cycle",
        "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely. Re-homing is highly recommended.",
    ),
    4: Code(
        "Probe fail",
        "Probe fail. The probe is not in the expected initial state before starting probe cycle, where G38.2 and G38.3 is not triggered and G38.4 and G38.5 is triggered.",
    ),
    5: Code(
        "Probe fail",
        "Probe fail. Probe did not contact the workpiece within the programmed travel for G38.2 and G38.4.",
    ),
    6: Code("Homing fail", "Homing fail. Reset during active homing cycle."),
    7: Code("Homing fail", "Homing fail. Safety door was opened during active homing cycle."),
    8: Code(
        "Homing fail",
        "Homing fail. Cycle failed to clear limit switch when pulling off. Try increasing pull-off setting or check wiring.",
    ),
    9: Code(
        "Homing fail",
        "Homing fail. Could not find limit switch within search distance. Defined as 1.5 * max_travel on search and 5 * pulloff on locate phases.",
    ),
    10: Code(
        "Homing fail", "Homing fail. On dual axis machines, could not find the second limit switch for self-squaring."
    ),
}

# Alarms after which the controller's machine position can no longer be trusted (the table says
# "position is likely lost" or the homing cycle that would have set it failed). Soft limit (2) halts
# before moving and the probe alarms (4, 5) stop a probing move under control.
POSITION_LOST_ALARMS: frozenset[int] = frozenset({1, 3, 6, 7, 8, 9, 10})


def error_code(code: int) -> Code:
    """The :class:`Code` for ``error:<code>``; a number GRBL 1.1 does not define (a newer or
    patched firmware) is named "Unknown error N" rather than refused."""
    return ERRORS.get(code, Code(f"Unknown error {code}", f"Unknown GRBL error code {code}."))


def alarm_code(code: int) -> Code:
    """The :class:`Code` for ``ALARM:<code>``; a number GRBL 1.1 does not define is named
    "Unknown alarm N" rather than refused."""
    return ALARMS.get(code, Code(f"Unknown alarm {code}", f"Unknown GRBL alarm code {code}."))
