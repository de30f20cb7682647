"""CiA 402: the transition table, statusword/controlword coding, and the simulated
Accelnet driven frame by frame from a bare python-can bus (scripted CAN bytes)."""
import itertools
import struct
import time
import uuid

import can
import pytest

from bridges import cia402
from bridges.accelnet import VELOCITY_LIMIT
from bridges.cia402 import Command, State
from bridges.sim_drive import EDS_PATH, ServoParams, SimDriveBus

NODE = 3


# --- the table ---------------------------------------------------------------------------
def test_table_has_the_standard_transitions():
    numbers = {t.number for t in cia402.TRANSITIONS}
    assert numbers == set(range(1, 17)) - {cia402.FAULT_TRANSITION}
    # each (state, command) leads to one place only
    keys = [(t.source, t.command) for t in cia402.TRANSITIONS if t.command is not None]
    assert len(keys) == len(set(keys))
    t = cia402.transition_for(State.OPERATION_ENABLED, Command.QUICK_STOP)
    assert (t.number, t.target) == (11, State.QUICK_STOP_ACTIVE)
    assert cia402.transition_for(State.SWITCH_ON_DISABLED, Command.ENABLE_OPERATION) is None


@pytest.mark.parametrize("source, numbers", [
    (State.SWITCH_ON_DISABLED, [2, 3, 4]),
    (State.READY_TO_SWITCH_ON, [3, 4]),
    (State.QUICK_STOP_ACTIVE, [16]),
    (State.FAULT, [15, 2, 3, 4]),
    (State.OPERATION_ENABLED, []),
])
def test_path_to_operation_enabled(source, numbers):
    assert [t.number for t in cia402.path(source, State.OPERATION_ENABLED)] == numbers


def test_walk_controlwords_are_0x06_0x07_0x0f():
    state, words = State.SWITCH_ON_DISABLED, []
    while (cmd := cia402.next_command(state, State.OPERATION_ENABLED)) is not None:
        words.append(cmd.controlword)
        state = cia402.transition_for(state, cmd).target
    assert words == [0x06, 0x07, 0x0F] and state is State.OPERATION_ENABLED


def test_next_command_waits_where_only_the_drive_can_move():
    assert cia402.next_command(State.NOT_READY_TO_SWITCH_ON, State.OPERATION_ENABLED) is None
    assert cia402.next_command(State.FAULT_REACTION_ACTIVE, State.OPERATION_ENABLED) is None
    assert cia402.next_command(None, State.OPERATION_ENABLED) is None


@pytest.mark.parametrize("state", list(State))
def test_statusword_round_trip_with_extra_bits(state):
    for flags in itertools.product([False, True], repeat=3):
        word = cia402.encode_statusword(state, target_reached=flags[0], warning=flags[1], mode_bit12=flags[2])
        assert cia402.decode_state(word) is state
        assert bool(word & cia402.SW_TARGET_REACHED) == flags[0]


@pytest.mark.parametrize("word, expected", [
    (0x0006, Command.SHUTDOWN), (0x0007, Command.SWITCH_ON), (0x000F, Command.ENABLE_OPERATION),
    (0x0000, Command.DISABLE_VOLTAGE), (0x0002, Command.QUICK_STOP), (0x000B, Command.QUICK_STOP),
    (0x001F, Command.ENABLE_OPERATION), (0x0005, Command.DISABLE_VOLTAGE),
])
def test_decode_command(word, expected):
    assert cia402.decode_command(word) is expected


def test_fault_reset_is_a_rising_edge():
    assert cia402.decode_command(0x80, previous=0x00) is Command.FAULT_RESET
    assert cia402.decode_command(0x80, previous=0x80) is None


def test_automatic_quick_stop_end_depends_on_option_code():
    qsa = State.QUICK_STOP_ACTIVE
    assert cia402.automatic_transition(qsa, quick_stop_done=True, quick_stop_option=2).number == 12
    assert cia402.automatic_transition(qsa, quick_stop_done=True, quick_stop_option=6) is None
    assert cia402.automatic_transition(qsa, quick_stop_done=False, quick_stop_option=2) is None


# CiA 402-2, object 0x605A: 0 disable drive function; 1-4 slow-down ramp, quick-stop ramp, current
# limit, voltage limit, then SWITCH_ON_DISABLED; 5-8 the same four ramps, then stay in QUICK_STOP_ACTIVE
STANDARD_OPTIONS = {0: ("coast", False), 1: ("slow_down", False), 2: ("quick_stop", False),
                    3: ("current_limit", False), 4: ("voltage_limit", False), 5: ("slow_down", True),
                    6: ("quick_stop", True), 7: ("current_limit", True), 8: ("voltage_limit", True)}


@pytest.mark.parametrize("code", range(9))
def test_quick_stop_option_codes_as_the_standard_says(code):
    ramp, holds = STANDARD_OPTIONS[code]
    option = cia402.quick_stop_option(code)
    assert (option.ramp.value, option.holds) == (ramp, holds)
    qsa = State.QUICK_STOP_ACTIVE
    end = cia402.automatic_transition(qsa, quick_stop_done=True, quick_stop_option=code)
    assert (end is None) if holds else (end.number, end.target) == (12, State.SWITCH_ON_DISABLED)
    # enable operation leaves QUICK_STOP_ACTIVE (16) only where the drive holds there
    back = cia402.transition_for(qsa, Command.ENABLE_OPERATION, quick_stop_option=code)
    assert (back.number, back.target) == (16, State.OPERATION_ENABLED) if holds else back is None
    # the master's walk: 16 for 5-8; for 0-4 nothing until the drive is in SWITCH_ON_DISABLED, then 2
    step = cia402.next_command(qsa, State.OPERATION_ENABLED, quick_stop_option=code)
    assert step is (Command.ENABLE_OPERATION if holds else None)
    assert cia402.next_command(State.SWITCH_ON_DISABLED, State.OPERATION_ENABLED,
                               quick_stop_option=code) is Command.SHUTDOWN


@pytest.mark.parametrize("code", [-1, 9, 32767, -32768, None])
def test_quick_stop_option_outside_the_standard_is_refused_by_value(code):
    with pytest.raises(ValueError, match=rf"0x605A must be one of 0-8 \(CiA 402-2\), got {code}"):
        cia402.quick_stop_option(code)


def test_supported_mode_bits_are_the_standard_layout():
    # CiA 402-2 0x6502: bit 0 pp, 1 vl, 2 pv, 3 tq, 5 hm, 6 ip, 7 csp, 8 csv, 9 cst
    assert cia402.SUPPORTED_MODE_BIT == {1: 1, 2: 2, 3: 4, 4: 8, 6: 32, 7: 64, 8: 128, 9: 256, 10: 512}
    assert cia402.supported_modes(1005) == [1, 3, 4, 6, 7, 8, 9, 10]  # a real Accelnet's 0x6502
    assert cia402.mode_names(cia402.supported_modes(0xA1)) == "pp, hm, csp"


# --- frame level against the simulated drive ------------------------------------------------
class Wire:
    """A bare CAN node on the simulated drive's virtual channel: send bytes, collect frames."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    def send(self, cob_id, data):
        self.bus.send(can.Message(arbitration_id=cob_id, data=bytes(data), is_extended_id=False))

    def frames(self, wait=0.05):
        out, end = [], time.monotonic() + wait
        while (m := self.bus.recv(max(0.0, end - time.monotonic()))) is not None:
            out.append((m.arbitration_id, bytes(m.data)))
        return out

    def expect(self, cob_id, wait=0.2):
        end = time.monotonic() + wait
        while time.monotonic() < end:
            m = self.bus.recv(max(0.0, end - time.monotonic()))
            if m is not None and m.arbitration_id == cob_id:
                return bytes(m.data)
        raise AssertionError(f"no frame 0x{cob_id:X} within {wait} s")

    def sdo_write(self, index, sub, value, size):
        ccs = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        self.send(0x600 + NODE, struct.pack("<BHB", ccs, index, sub) + value.to_bytes(4, "little", signed=value < 0))
        return self.expect(0x580 + NODE)

    def sdo_read(self, index, sub=0):
        self.send(0x600 + NODE, struct.pack("<BHB", 0x40, index, sub) + bytes(4))
        reply = self.expect(0x580 + NODE)
        assert reply[0] & 0xE0 == 0x40, f"SDO read 0x{index:04X} aborted: {reply.hex()}"
        return struct.unpack_from("<i", reply, 4)[0]

    def close(self):
        self.bus.shutdown()


@pytest.fixture
def wire():
    channel = f"test-cia402-{uuid.uuid4().hex}"
    wire = Wire(channel)  # listening before the drive boots, so the boot-up frame is seen
    sim = SimDriveBus(channel, [NODE], [1000])
    try:
        yield wire, sim[NODE]
    finally:
        sim.close()
        wire.close()


def statusword_frames(frames):
    return [struct.unpack_from("<H", d)[0] for cob, d in frames if cob == 0x180 + NODE]


def test_boot_up_and_nmt_start(wire):
    w, drive = wire
    assert w.expect(0x700 + NODE) == b"\x00"  # boot-up
    assert drive.nmt_state == "PRE-OPERATIONAL"
    w.send(0x000, [0x01, NODE])
    time.sleep(0.02)
    assert drive.nmt_state == "OPERATIONAL"


def test_controlwords_walk_the_statusword_to_operation_enabled(wire):
    w, drive = wire
    w.frames()
    w.send(0x000, [0x01, NODE])  # NMT start: the EDS's default PDOs (RPDO1 = controlword, TPDO1 = statusword)
    time.sleep(0.02)
    seen = []
    for cw in (0x06, 0x07, 0x0F):
        w.send(0x200 + NODE, struct.pack("<H", cw))
        seen.append(statusword_frames(w.frames())[-1])
    # Ready to switch on, Switched on, Operation enabled; voltage enabled (bit 4) and remote (bit 9) set
    assert seen == [0x0231, 0x0233, 0x0237]
    assert [cia402.decode_state(s) for s in seen] == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                                      State.OPERATION_ENABLED]
    w.send(0x200 + NODE, struct.pack("<H", 0x02))  # quick stop: transition 11, bit 5 low
    assert statusword_frames(w.frames())[-1] == 0x0217
    w.send(0x080, b"")  # a SYNC: the axis is at rest, so with option code 2 the drive goes on to 12
    assert cia402.decode_state(statusword_frames(w.frames())[-1]) is State.SWITCH_ON_DISABLED


def test_sdo_configuration_and_refusals(wire):
    w, drive = wire
    reply = w.sdo_write(cia402.MODES_OF_OPERATION, 0, 8, 1)
    assert reply[0] == 0x60  # download acknowledged
    assert w.sdo_read(cia402.MODES_OF_OPERATION_DISPLAY) & 0xFF == 8
    assert w.sdo_read(cia402.SUPPORTED_DRIVE_MODES) == 0b10100001  # pp (bit 0), hm (bit 5), csp (bit 7)
    reply = w.sdo_write(cia402.MODES_OF_OPERATION, 0, 5, 1)  # no mode 5 on an Accelnet
    assert reply[0] == 0x80 and struct.unpack_from("<I", reply, 4)[0] == 0x06090030
    reply = w.sdo_write(0x1A00, 1, (0x1000 << 16) | 32, 4)  # device type is not PDO-mappable
    assert reply[0] == 0x80 and struct.unpack_from("<I", reply, 4)[0] == 0x06040041
    assert w.sdo_read(cia402.POSITION_ACTUAL) == 1000



def test_a_value_written_over_sdo_or_by_the_drive_is_read_back_at_once(wire):
    """The drive decodes each stored object once and keeps the value with the bytes it came from: every
    write (an SDO download, the drive's own update, a reset to power-up values) must be seen at once."""
    w, drive = wire
    for value in (1234, 5678, 5678, 91011):
        assert w.sdo_write(VELOCITY_LIMIT, 0, value, 4)[0] == 0x60
        assert drive._get(VELOCITY_LIMIT) == value
        assert w.sdo_read(VELOCITY_LIMIT) == value
    drive._put(cia402.POSITION_ACTUAL, 0, 4321)
    assert drive._get(cia402.POSITION_ACTUAL) == 4321 and w.sdo_read(cia402.POSITION_ACTUAL) == 4321
    drive._put(cia402.POSITION_ACTUAL, 0, 4321)     # the same value again: nothing to store
    drive._put(cia402.POSITION_ACTUAL, 0, -7)
    assert drive._get(cia402.POSITION_ACTUAL) == -7 and w.sdo_read(cia402.POSITION_ACTUAL) == -7
    w.send(0x000, [0x81, NODE])                     # NMT reset node: every object back to power-up
    time.sleep(0.05)
    assert drive._get(VELOCITY_LIMIT) != 91011
    assert w.sdo_read(VELOCITY_LIMIT) == drive._get(VELOCITY_LIMIT)

CSP_SETUP = [  # RPDO1 = controlword + target position, TPDO1 = statusword + position actual, both on SYNC
    (0x1400, 1, 0x80000200 + NODE, 4), (0x1600, 0, 0, 1), (0x1600, 1, 0x60400010, 4),
    (0x1600, 2, 0x607A0020, 4), (0x1600, 0, 2, 1), (0x1400, 2, 1, 1), (0x1400, 1, 0x200 + NODE, 4),
    (0x1800, 1, 0x80000180 + NODE, 4), (0x1A00, 0, 0, 1), (0x1A00, 1, 0x60410010, 4),
    (0x1A00, 2, 0x60640020, 4), (0x1A00, 0, 2, 1), (0x1800, 2, 1, 1), (0x1800, 1, 0x180 + NODE, 4),
    (cia402.MODES_OF_OPERATION, 0, 8, 1), (cia402.INTERPOLATION_PERIOD, 1, 10, 1),
]


def csp_enabled(w, extra=()):
    """Configure CSP over SDO, start, enable with target = actual; returns the position."""
    for index, sub, value, size in CSP_SETUP + list(extra):
        assert w.sdo_write(index, sub, value, size)[0] == 0x60, hex(index)
    w.send(0x000, [0x01, NODE])
    time.sleep(0.02)
    for cw in (0x06, 0x07, 0x0F):
        w.send(0x200 + NODE, struct.pack("<Hi", cw, 1000))
        w.send(0x080, b"")
        time.sleep(0.01)
    w.frames()
    return 1000


def run_csp(w, targets, cw=0x0F):
    """One SYNC per target (with controlword ``cw``), 10 ms apart; the (statusword, position) answers
    and EMCY codes seen."""
    answers, emcy = [], []

    def take(frames):
        for cob, data in frames:
            if cob == 0x180 + NODE:
                answers.append(struct.unpack("<Hi", data))
            elif cob == 0x080 + NODE:
                emcy.append(struct.unpack_from("<H", data)[0])

    due = time.monotonic()
    for target in targets:
        w.send(0x200 + NODE, struct.pack("<Hi", cw, target))
        w.send(0x080, b"")
        due += 0.01  # SYNCs on a 10 ms grid, not 10 ms after the last one's work (a loaded machine drifts)
        time.sleep(max(0.0, due - time.monotonic()))
        take(w.frames(0.0))
    take(w.frames(0.05))   # what the drive's thread answered late (a loaded machine)
    return answers, emcy


def test_sim_drive_velocity_limit_builds_a_following_error_fault(wire):
    w, drive = wire
    # tracking error fault at 4000 counts; the velocity loop limited to 16000 counts/s by SDO (0x2103, 0.1 counts/s)
    start = csp_enabled(w, [(0x2120, 0, 4000, 4), (VELOCITY_LIMIT, 0, 160_000, 4)])
    # 1000 counts per 10 ms = 100000 counts/s, far above the limit: the axis falls behind even when a loaded
    # machine sends the SYNCs tens of ms late (a late SYNC lets it catch up for longer)
    targets = [start + 1000 * (k + 1) for k in range(25)]
    answers, emcy = run_csp(w, targets[:4])
    speed = w.sdo_read(cia402.VELOCITY_ACTUAL) * 0.1  # 0.1 counts/s units
    assert 8000 < speed <= 16000
    more, emcy = run_csp(w, targets[4:])
    assert emcy == [cia402.EMCY_FOLLOWING_ERROR]
    assert cia402.decode_state(more[-1][0]) is State.FAULT


def test_sim_drive_over_travel_fault(wire):
    w, drive = wire
    start = csp_enabled(w, [(cia402.SOFTWARE_POSITION_LIMIT, 1, 0, 4),
                            (cia402.SOFTWARE_POSITION_LIMIT, 2, 1500, 4)])
    answers, emcy = run_csp(w, [start + 100 * (k + 1) for k in range(12)])  # 10 mm/s towards 1500
    assert emcy == [cia402.EMCY_REFERENCE_LIMIT]
    assert cia402.decode_state(answers[-1][0]) is State.FAULT
    assert answers[-1][1] < 1500 + 200  # stopped just beyond the limit


def test_remapped_synchronous_pdos_and_csp_motion(wire):
    w, drive = wire
    for index, sub, value, size in [
        (0x1400, 1, 0x80000200 + NODE, 4), (0x1600, 0, 0, 1), (0x1600, 1, 0x60400010, 4),
        (0x1600, 2, 0x607A0020, 4), (0x1600, 0, 2, 1), (0x1400, 2, 1, 1), (0x1400, 1, 0x200 + NODE, 4),
        (0x1800, 1, 0x80000180 + NODE, 4), (0x1A00, 0, 0, 1), (0x1A00, 1, 0x60410010, 4),
        (0x1A00, 2, 0x60640020, 4), (0x1A00, 0, 2, 1), (0x1800, 2, 1, 1), (0x1800, 1, 0x180 + NODE, 4),
        (cia402.MODES_OF_OPERATION, 0, 8, 1), (cia402.INTERPOLATION_PERIOD, 1, 10, 1),
    ]:
        assert w.sdo_write(index, sub, value, size)[0] == 0x60, hex(index)
    w.send(0x000, [0x01, NODE])
    time.sleep(0.02)
    w.frames()
    states = []
    for cw in (0x06, 0x07, 0x0F):  # synchronous RPDO: latched at the next SYNC, seen in the TPDO after it
        w.send(0x200 + NODE, struct.pack("<Hi", cw, 1000))
        w.send(0x080, b"")
        w.expect(0x180 + NODE)
        w.send(0x080, b"")
        sw, pos = struct.unpack("<Hi", w.expect(0x180 + NODE))
        states.append(cia402.decode_state(sw))
    assert states == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert sw & cia402.SW_SETPOINT_ACK  # CSP: drive follows the command value
    target = 1000
    for _ in range(40):  # 100 counts per 10 ms = 10 mm/s at 1.6e6 counts/m
        target += 100
        w.send(0x200 + NODE, struct.pack("<Hi", 0x0F, target))
        w.send(0x080, b"")
        sw, pos = struct.unpack("<Hi", w.expect(0x180 + NODE))
        time.sleep(0.01)
    assert abs(pos - target) < 250  # within about one period of motion behind the setpoint
    assert cia402.decode_state(sw) is State.OPERATION_ENABLED


def test_fault_sends_emcy_and_fault_reset_clears_it(wire):
    w, drive = wire
    w.send(0x000, [0x01, NODE])
    time.sleep(0.02)
    for cw in (0x06, 0x07, 0x0F):
        w.send(0x200 + NODE, struct.pack("<H", cw))
    w.frames()
    drive.inject_fault("following_error")
    emcy = w.expect(0x080 + NODE)
    assert struct.unpack_from("<HB", emcy) == (0x8611, 0x21)
    w.send(0x080, b"")  # the fault reaction ends at the next servo update
    assert cia402.decode_state(statusword_frames(w.frames())[-1]) is State.FAULT
    assert w.sdo_read(0x1003, 1) == 0x8611  # error history
    w.send(0x200 + NODE, struct.pack("<H", 0x80))  # fault reset: transition 15
    frames = w.frames()
    assert (0x080 + NODE, bytes(8)) in frames  # EMCY "error reset"
    assert cia402.decode_state(statusword_frames(frames)[-1]) is State.SWITCH_ON_DISABLED
    with pytest.raises(ValueError, match="unknown fault kind"):
        drive.inject_fault("overheat")


def test_homing_on_current_position(wire):
    w, drive = wire
    for index, sub, value, size in [(cia402.HOMING_METHOD, 0, 35, 1), (cia402.HOME_OFFSET, 0, 123456, 4),
                                    (cia402.MODES_OF_OPERATION, 0, 6, 1)]:
        assert w.sdo_write(index, sub, value, size)[0] == 0x60
    w.send(0x000, [0x01, NODE])
    time.sleep(0.02)
    for cw in (0x06, 0x07, 0x0F, 0x1F):  # bit 4 rising edge starts homing
        w.send(0x200 + NODE, struct.pack("<H", cw))
    sw = statusword_frames(w.frames())[-1]
    assert sw & cia402.SW_HOMING_ATTAINED and sw & cia402.SW_TARGET_REACHED
    assert w.sdo_read(cia402.POSITION_ACTUAL) == 123456
    assert drive.physical_counts == pytest.approx(1000)  # homing moves nothing


def test_packaged_eds_is_the_corrected_copley_file():
    text = EDS_PATH.read_text()
    assert "Lines=0" in text and "VendorNumber=0x000000AB" in text


# --- quick stop option codes and supported modes, over SDO / RPDO / SYNC ---------------------------
def test_supported_drive_modes_are_exactly_the_modes_0x6060_accepts(wire):
    w, drive = wire
    advertised = w.sdo_read(cia402.SUPPORTED_DRIVE_MODES)
    bits = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}  # CiA 402-2 layout of 0x6502
    accepted, refused = set(), set()
    for mode in range(-128, 128):
        reply = w.sdo_write(cia402.MODES_OF_OPERATION, 0, mode, 1)
        if reply[0] == 0x60:
            accepted.add(mode)
            assert w.sdo_read(cia402.MODES_OF_OPERATION_DISPLAY) & 0xFF == mode & 0xFF
        else:
            assert reply[0] == 0x80 and struct.unpack_from("<I", reply, 4)[0] == 0x06090030, (mode, reply.hex())
            refused.add(mode)
    assert accepted == {0} | {m for m, b in bits.items() if advertised >> b & 1}  # 0: no mode
    assert accepted == {0, 1, 6, 8}  # what the simulation implements: pp, homing, csp
    assert advertised & ~sum(1 << b for b in bits.values()) == 0  # no reserved bit set


def test_quick_stop_option_code_outside_0_to_8_is_refused(wire):
    w, drive = wire
    for code in (-1, 9, 100):
        reply = w.sdo_write(cia402.QUICK_STOP_OPTION, 0, code, 2)
        assert reply[0] == 0x80 and struct.unpack_from("<I", reply, 4)[0] == 0x06090030, code
    for code in range(9):
        assert w.sdo_write(cia402.QUICK_STOP_OPTION, 0, code, 2)[0] == 0x60
        assert w.sdo_read(cia402.QUICK_STOP_OPTION) & 0xFFFF == code


PROFILE_DECEL = 2e5      # counts/s^2 written to 0x6084 (the slow-down ramp)
QUICK_STOP_DECEL = 8e5   # counts/s^2 written to 0x6085 (the quick-stop ramp)
COAST_DECEL = 1e5        # friction of the simulated axis with the power stage off
CURRENT_LIMIT = ServoParams().max_accel_counts_s2  # the hardest stop the simulated axis can make


@pytest.fixture
def coasting_wire():
    """As ``wire``, with an axis whose friction (``COAST_DECEL``) tells coasting from every ramp."""
    channel = f"test-cia402-{uuid.uuid4().hex}"
    wire = Wire(channel)
    sim = SimDriveBus(channel, [NODE], [1000], ServoParams(coast_decel_counts_s2=COAST_DECEL))
    try:
        yield wire, sim[NODE]
    finally:
        sim.close()
        wire.close()


def moving_at_speed(w, code):
    """Quick stop option ``code`` and both ramps set; the axis cruising at 30000 counts/s in profile
    position (whose profile, unlike CSP's interpolation, does not depend on when the SYNCs come).
    Returns (target, velocity in counts/s at the next SYNC)."""
    csp_enabled(w, [(cia402.MODES_OF_OPERATION, 0, cia402.MODE_PROFILE_POSITION, 1),
                    (cia402.QUICK_STOP_OPTION, 0, code, 2),
                    (cia402.PROFILE_VELOCITY, 0, 300_000, 4),        # 0.1 counts/s units
                    (cia402.PROFILE_ACCELERATION, 0, 160_000, 4),    # 10 counts/s^2 units
                    (cia402.PROFILE_DECELERATION, 0, int(PROFILE_DECEL / 10), 4),
                    (cia402.QUICK_STOP_DECELERATION, 0, int(QUICK_STOP_DECEL / 10), 4)])
    target = 1000 + 500_000  # far away: still cruising when the quick stop comes
    for _ in range(20):  # bit 4 rising at the first SYNC: new set-point, go
        # SYNCs handled in a burst by a starved drive thread integrate little time: go on until at speed
        run_csp(w, [target] * 4, cw=0x1F)
        v0 = w.sdo_read(cia402.VELOCITY_ACTUAL) * 0.1  # the state the next SYNC samples
        if abs(v0 - 30000) < 300:
            break
    assert v0 == pytest.approx(30000, rel=0.01)
    return target, v0


def stop_until_at_rest(w, target, cw=0x02):
    """SYNCs with ``cw`` until the position stands still for three SYNCs; the (statusword, position) answers."""
    answers, emcy = [], []
    for _ in range(10):  # 45 SYNCs are enough unless a starved drive thread handles them in bursts
        more, more_emcy = run_csp(w, [target] * (45 if not answers else 15), cw=cw)
        answers += more
        emcy += more_emcy
        if len({pos for _, pos in answers[-3:]}) == 1:
            break
    return answers, emcy


@pytest.mark.parametrize("code", range(9))
def test_quick_stop_ramp_and_end_state_follow_the_option_code(coasting_wire, code):
    w, drive = coasting_wire
    target, v0 = moving_at_speed(w, code)
    answers, emcy = stop_until_at_rest(w, target)  # quick stop latched at the first SYNC (bit 4 low)
    assert emcy == []
    x0 = answers[0][1]  # sampled at the SYNC that latched the quick stop
    states = [cia402.decode_state(sw) for sw, _ in answers[1:]]
    ramp, holds = STANDARD_OPTIONS[code]
    decel = {"coast": COAST_DECEL, "slow_down": PROFILE_DECEL, "quick_stop": QUICK_STOP_DECEL,
             "current_limit": CURRENT_LIMIT, "voltage_limit": CURRENT_LIMIT}[ramp]
    expected = v0 * v0 / (2 * decel)
    travelled = answers[-1][1] - x0
    assert abs(travelled - expected) <= 0.1 * expected + 20, (code, travelled, expected)
    assert answers[-1][1] == answers[-2][1]  # at rest
    final = State.QUICK_STOP_ACTIVE if holds else State.SWITCH_ON_DISABLED
    assert states[-1] is final
    if code == 0:  # drive function off at once: SWITCH_ON_DISABLED while the axis still runs on
        assert states[0] is State.SWITCH_ON_DISABLED and answers[2][1] - answers[1][1] > 100
    else:  # ramping down in QUICK_STOP_ACTIVE (statusword bit 5 low), then where the code says
        assert states[0] is State.QUICK_STOP_ACTIVE and not answers[1][0] & cia402.SW_QUICK_STOP
        assert set(states) == {State.QUICK_STOP_ACTIVE, final}


@pytest.mark.parametrize("code", [1, 5])
def test_enable_operation_ends_a_quick_stop_only_for_codes_5_to_8(coasting_wire, code):
    w, drive = coasting_wire
    target, v0 = moving_at_speed(w, code)
    assert w.sdo_write(cia402.PROFILE_DECELERATION, 0, 5000, 4)[0] == 0x60  # slow-down ramp 0.6 s from 30000 counts/s
    stopping, _ = run_csp(w, [target] * 2, cw=0x02)
    assert cia402.decode_state(stopping[-1][0]) is State.QUICK_STOP_ACTIVE
    answers, _ = run_csp(w, [target] * 3, cw=0x0F)  # enable operation
    states = [cia402.decode_state(sw) for sw, _ in answers[1:]]
    if code == 5:  # transition 16: following the target again
        assert states == [State.OPERATION_ENABLED] * 2
    else:  # no transition 16 for 0-4: the stop runs on in QUICK_STOP_ACTIVE
        assert states == [State.QUICK_STOP_ACTIVE] * 2
