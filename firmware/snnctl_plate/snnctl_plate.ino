/*
 * snnctl_plate.ino -- reference firmware of a hobby ball-on-plate for snnctl.
 *
 * Board: Arduino Uno / Nano (ATmega328P, 16 MHz). Speaks the plate serial protocol v1 rev 1.1
 * (docs/reference/protocol.md) exactly as snnctl/protocol.py parses it, reads a 4-wire
 * resistive touch screen on A0..A3 the Adafruit TouchScreen way and drives two hobby servos on
 * D9/D10 from Timer1 in fast PWM mode 14 (TOP = ICR1 = 39999, clock / 8: 50 Hz frames, pulse
 * (OCR1x + 1) * 0.5 us). Every constant is in plate_config.h.
 *
 * Build: `make -C firmware` (avr-g++ -x c++ with avr-libc only) or open this folder in the
 * Arduino IDE (board "Arduino Uno" or "Nano", ATmega328P) and upload.
 *
 * --- Why this sketch links cleanly inside the Arduino IDE -------------------------------
 * The sketch defines its own main() and uses avr-libc registers only. The IDE compiles the
 * Arduino core into an archive (core.a) and links the sketch's object before it; an archive
 * member is only pulled in to resolve a symbol that is still undefined. main() is defined here,
 * so the core's main.cpp (init(), setup(), loop(), serialEventRun()) is never pulled in, and
 * with it neither wiring.c (which defines ISR(TIMER0_OVF_vect) for millis()) nor
 * HardwareSerial0.cpp (ISR(USART_RX_vect), ISR(USART_UDRE_vect)). The sketch does not call
 * millis(), delay(), Serial or any other core function. Beyond that, it defines NO interrupt
 * vector at all: UART, ADC and Timer1 are polled from one main loop of short steps with the
 * receiver polled between any two; the longest gap between receive polls is measured
 * (plate_diag.rx_gap_max_ticks) and must stay below two byte times at 115200 baud (the
 * USART's 2-byte receive FIFO), so no vector name can clash with the core even if someone adds
 * a core call later. Names that Arduino.h defines as macros (min, max, abs, round, HIGH, LOW,
 * INPUT, OUTPUT, DEFAULT, bit, ...) are not used as identifiers here. setup() and loop() are
 * not needed: nothing references them.
 *
 * --- Behaviour ----------------------------------------------------------------------------
 * Lines are `$BODY*HH\n` (NMEA XOR checksum, `\r` before `\n` accepted, at most 80 bytes).
 * A malformed line (too long, no '$', bad checksum, unknown type, wrong field count, a field
 * that is not an integer, an integer out of range) is discarded and counted per reason in
 * plate_diag.discards[] in the order of protocol.py's Reject enum. Host -> plate:
 *   HELLO            answered with `$HELLO,1,snnctl-plate-<version>-<timing>*HH`
 *   CMD,seq,tx,ty    tilts (urad) clamped to +-TILT_*_LIMIT_URAD and applied at the next
 *                    servo frame; seq equal to the last applied seq is a resend (tilts applied
 *                    again; lock-step: answered at once with a fresh reading, no new period)
 *   LEVEL            tilt (0, 0) at the next servo frame, no answer
 * Plate -> host: `$POS,ack,t_us,x_um,y_um,touch*HH` (ack 65535 before the first CMD; t_us
 * the plate clock when the reading was completed; x, y 0 when touch = 0) and
 * `$ERR,code,text*HH` for a sensor fault (an open screen layer; the plate levels itself).
 * Timing (build time, PLATE_TIMING): streaming sends POS every 1/PLATE_STREAM_RATE_HZ s;
 * lock-step answers each new CMD with one POS at the start of the next servo frame (the moment
 * its tilt is applied), so one CMD is one 20 ms control period.
 * Watchdog: no CMD for PLATE_WATCHDOG_US and the plate goes level; the level pulse is
 * scheduled one servo frame early so that the first level pulse starts within the watchdog
 * time of the last CMD.
 *
 * --- Diagnostics ----------------------------------------------------------------------------
 * The counters are not sent on the wire (protocol v1 has no message for them: the host would
 * discard it as unknown_type). They live in RAM at the ELF symbol `plate_diag` (struct
 * PlateDiag below, little-endian, layout PLATE_DIAG_LAYOUT): the HIL harness reads them with
 * its PEEK command; on a real board read them with a debugger (avarice/dwire) at the same
 * address (`avr-nm snnctl_plate.elf | grep plate_diag`).
 */
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <stdint.h>
#include <string.h>

#include "plate_config.h"

/* ------------------------------------------------------------------ derived constants ---- */
#define PLATE_STR2(x) #x
#define PLATE_STR(x) PLATE_STR2(x)
#if PLATE_TIMING == PLATE_TIMING_LOCKSTEP
#define PLATE_TIMING_NAME "lockstep"
#elif PLATE_TIMING == PLATE_TIMING_STREAMING
#define PLATE_TIMING_NAME "streaming-" PLATE_STR(PLATE_STREAM_RATE_HZ) "Hz"
#else
#error "PLATE_TIMING must be PLATE_TIMING_STREAMING or PLATE_TIMING_LOCKSTEP"
#endif
/* The HELLO firmware id: name, version, timing (printable ASCII without ',', '*', '$'). */
#define PLATE_FIRMWARE_ID PLATE_FIRMWARE_NAME "-" PLATE_FIRMWARE_VERSION "-" PLATE_TIMING_NAME

static_assert(PLATE_STREAM_RATE_HZ >= 1 && PLATE_STREAM_RATE_HZ <= 200,
              "PLATE_STREAM_RATE_HZ must be 1..200 (a POS line takes ~3.8 ms at 115200 baud)");
static const uint32_t STREAM_PERIOD_US = 1000000UL / PLATE_STREAM_RATE_HZ;

/* UART: UBRR for double speed, rounded to the nearest divisor. */
static const uint16_t UART_UBRR = (uint16_t)((F_CPU + 4UL * PLATE_BAUD) / (8UL * PLATE_BAUD) - 1UL);

/* Servo: pulse ticks (0.5 us) per urad of plate tilt, in Q20 fixed point:
 * ticks = LINKAGE_RATIO * SERVO_US_PER_RAD * SERVO_TICKS_PER_US * tilt_urad / 1e6. */
#define SERVO_GAIN_SHIFT 20
static const int32_t SERVO_GAIN_Q20 = (int32_t)(LINKAGE_RATIO * SERVO_US_PER_RAD *
    SERVO_TICKS_PER_US * (double)(1L << SERVO_GAIN_SHIFT) / 1.0e6 + 0.5);
static_assert((double)TILT_X_LIMIT_URAD * LINKAGE_RATIO * SERVO_US_PER_RAD * SERVO_TICKS_PER_US
              * (double)(1L << SERVO_GAIN_SHIFT) / 1.0e6 < 2147483647.0 &&
              (double)TILT_Y_LIMIT_URAD * LINKAGE_RATIO * SERVO_US_PER_RAD * SERVO_TICKS_PER_US
              * (double)(1L << SERVO_GAIN_SHIFT) / 1.0e6 < 2147483647.0,
              "tilt limit * servo gain overflows the int32 fixed-point product");
static const int16_t SERVO_X_CENTRE_TICKS = (int16_t)(SERVO_X_CENTRE_US * SERVO_TICKS_PER_US + 0.5);
static const int16_t SERVO_Y_CENTRE_TICKS = (int16_t)(SERVO_Y_CENTRE_US * SERVO_TICKS_PER_US + 0.5);
static const int16_t SERVO_MIN_TICKS = SERVO_PULSE_MIN_US * SERVO_TICKS_PER_US;
static const int16_t SERVO_MAX_TICKS = SERVO_PULSE_MAX_US * SERVO_TICKS_PER_US;
static_assert(SERVO_PULSE_MAX_US * SERVO_TICKS_PER_US < SERVO_FRAME_TICKS, "pulse longer than a frame");
static_assert(SERVO_FRAME_US == SERVO_FRAME_TICKS / SERVO_TICKS_PER_US, "frame ticks and us disagree");
static_assert(F_CPU / SERVO_TIMER_PRESCALER == 1000000UL * SERVO_TICKS_PER_US,
              "Timer1 clock must be SERVO_TICKS_PER_US MHz");

/* The watchdog trips one frame early: its level pulse then starts within PLATE_WATCHDOG_US. */
static const uint32_t WATCHDOG_TRIP_US = PLATE_WATCHDOG_US - SERVO_FRAME_US;

/* Touch screen. */
#define TOUCH_SAMPLES (1 << TOUCH_SAMPLES_LOG2)
static_assert(TOUCH_SAMPLES_LOG2 >= 0 && TOUCH_SAMPLES_LOG2 <= 3, "TOUCH_SAMPLES_LOG2 must be 0..3");
static_assert(2000.0 * ADC_FULL_SCALE * ADC_FULL_SCALE < 4294967295.0 &&
              (double)TOUCH_RTOUCH_MAX_OHM * ADC_FULL_SCALE * ADC_FULL_SCALE < 4294967295.0 &&
              (double)TOUCH_X_PLATE_OHM * ADC_FULL_SCALE * ADC_FULL_SCALE < 4294967295.0,
              "pressure arithmetic overflows uint32");
static const uint8_t TOUCH_MASK = (uint8_t)((1 << TOUCH_XP_BIT) | (1 << TOUCH_YP_BIT) |
                                            (1 << TOUCH_XM_BIT) | (1 << TOUCH_YM_BIT));

/* Protocol. */
static const uint16_t ACK_NONE = 65535;          /* ack before the first CMD */
static const int32_t MAX_ABS_FIELD = 1000000000L; /* protocol.py MAX_ABS_FIELD */
static const uint32_t SEQ_MAX = 65535;

/* Discard reasons, in the order of protocol.py's Reject enum. */
enum Discard : uint8_t {
  DISCARD_TOO_LONG = 0, DISCARD_NO_DOLLAR, DISCARD_BAD_CHECKSUM, DISCARD_UNKNOWN_TYPE,
  DISCARD_FIELD_COUNT, DISCARD_NOT_INTEGER, DISCARD_OUT_OF_RANGE, DISCARD_REASONS
};

/* ------------------------------------------------------------------------ diagnostics ---- */
#define PLATE_DIAG_MAGIC 0x44504E53UL   /* "SNPD" little-endian */
#define PLATE_DIAG_LAYOUT 1
struct PlateDiag {
  uint32_t magic;               /* PLATE_DIAG_MAGIC */
  uint16_t layout;              /* PLATE_DIAG_LAYOUT */
  uint16_t size;                /* sizeof(PlateDiag) */
  uint32_t discards[DISCARD_REASONS]; /* discarded lines by reason (protocol.py Reject order) */
  uint32_t lines_ok;            /* valid lines received */
  uint32_t hellos;              /* HELLO lines received */
  uint32_t cmds;                /* CMD lines received (resends included) */
  uint32_t resends;             /* CMD lines repeating the last applied seq */
  uint32_t levels;              /* LEVEL lines received */
  uint32_t clamped;             /* tilt values clamped to the limits (per axis) */
  uint32_t watchdog_trips;      /* times the watchdog levelled the plate */
  uint32_t pos_sent;            /* POS lines queued */
  uint32_t err_sent;            /* ERR lines queued */
  uint32_t tx_dropped;          /* lines dropped: transmit ring full */
  uint32_t rx_overruns;         /* bytes lost in the USART (DOR0) */
  uint32_t rx_frame_errors;     /* bytes with a framing error (FE0) */
  uint32_t readings;            /* completed touch-screen readings */
  uint32_t frames;              /* servo frames (50 Hz) since reset */
  uint32_t rx_line_overruns;    /* lines lost: a second line completed before the first was
                                   handled (never expected) */
  uint16_t rx_gap_max_ticks;    /* longest time between two receive polls, Timer1 ticks
                                   (0.5 us); must stay below two byte times (2-byte FIFO) */
  uint16_t sensor_fault;        /* 0, or the PLATE_ERR_* code of the present fault */
  int16_t pulse_ticks[2];       /* pulse widths (ticks, 0.5 us) of the x, y servo in force */
};

/* Touch measurement phases: which pins drive, which channel is read. */
enum Phase : uint8_t {
  PHASE_X = 0, PHASE_Y, PHASE_Z1, PHASE_Z2, PHASE_CONT_X, PHASE_CONT_Y, PHASES
};
struct PhaseDef {
  uint8_t ddr;      /* PORTC bits driven (outputs) */
  uint8_t port;     /* of those, the ones driven high */
  uint8_t channel;  /* ADC channel read */
};

/* ---------------------------------------------------------------------------- state ---- */
extern "C" {
/* The diagnostic counters at a known symbol (see the header comment). */
PlateDiag plate_diag;
}

static const PhaseDef PHASE_DEFS[PHASES] PROGMEM = {
  /* X: X+ high, X- low, read the Y layer at Y+ (the contact's voltage along X). */
  {(1 << TOUCH_XP_BIT) | (1 << TOUCH_XM_BIT), (1 << TOUCH_XP_BIT), TOUCH_YP_BIT},
  /* Y: Y+ high, Y- low, read the X layer at X-. */
  {(1 << TOUCH_YP_BIT) | (1 << TOUCH_YM_BIT), (1 << TOUCH_YP_BIT), TOUCH_XM_BIT},
  /* Z1, Z2 (pressure): X+ low, Y- high, read X- (z1) and Y+ (z2). */
  {(1 << TOUCH_XP_BIT) | (1 << TOUCH_YM_BIT), (1 << TOUCH_YM_BIT), TOUCH_XM_BIT},
  {(1 << TOUCH_XP_BIT) | (1 << TOUCH_YM_BIT), (1 << TOUCH_YM_BIT), TOUCH_YP_BIT},
  /* Continuity: X+ high alone, X- must follow through the layer; same for Y. */
  {(1 << TOUCH_XP_BIT), (1 << TOUCH_XP_BIT), TOUCH_XM_BIT},
  {(1 << TOUCH_YP_BIT), (1 << TOUCH_YP_BIT), TOUCH_YM_BIT},
};

struct Touch {
  uint8_t phase;            /* Phase being measured */
  uint8_t samples_left;     /* conversions still to take in this phase */
  uint8_t converting;       /* an ADC conversion is running */
  uint8_t readings_to_check;/* readings until the next continuity check */
  uint8_t check_failures;   /* consecutive failed continuity checks */
  uint8_t checking;         /* this pass includes the continuity phases */
  uint32_t settle_from_us;  /* when the drive of this phase was set */
  uint16_t sum[PHASES];     /* sum of the conversions per phase */
  /* The newest complete reading. */
  uint8_t touch;            /* 1: valid touch */
  int32_t x_um, y_um;       /* position from the plate centre */
  uint32_t t_us;            /* plate clock when it was completed */
};

/* A received line, scanned while its bytes arrive (so that handling it is short). */
#define LINE_COMMAS 3                /* comma positions kept: CMD has 3 */
struct Line {
  char text[PLATE_MAX_LINE_BYTES];   /* the bytes before '\n' */
  uint8_t len;
  uint8_t xor_all;                   /* XOR of text[1..len) */
  uint8_t xor_before_star;           /* XOR of text[1..last '*') */
  int8_t star;                       /* index of the last '*', -1: none */
  int8_t last_non_ascii;             /* index of the last byte >= 0x80, -1: none */
  uint8_t commas;                    /* number of ',' */
  uint8_t comma_at[LINE_COMMAS];     /* their first positions */
};

struct Link {
  Line line[2];                    /* ping-pong: one being received, one waiting */
  uint8_t receiving;               /* index of the line being received */
  uint8_t waiting;                 /* the other line is complete and not handled yet */
  uint8_t rx_overflow;             /* dropping bytes up to the next '\n' (a too long line) */
  uint16_t last_rx_poll_tick;      /* TCNT1 at the previous receive poll */
  char tx[PLATE_TX_BUFFER_BYTES];  /* transmit ring (indices wrap as uint8_t) */
  uint8_t tx_head, tx_tail;        /* write at head, send from tail */
};
static_assert(PLATE_TX_BUFFER_BYTES == 256, "the transmit ring's indices wrap as uint8_t");

struct Control {
  uint16_t ack;             /* seq of the last CMD applied (ACK_NONE before the first) */
  uint8_t have_cmd;         /* a CMD has been applied since reset */
  uint8_t answer_due;       /* lock-step: a POS is due once frame answer_frame started */
  uint32_t answer_frame;    /* lock-step: plate_diag.frames of the frame applying the CMD */
  int16_t staged_ticks[2];  /* pulse widths to apply at the next frame start */
  uint8_t watchdog_armed;   /* a CMD came and the watchdog has not tripped since */
  uint32_t last_cmd_us;     /* plate clock of the last CMD */
  uint32_t next_stream_us;  /* streaming: when the next POS is due */
  uint32_t next_err_us;     /* when the ERR of a lasting fault is repeated */
};

static uint32_t g_frame_base_us;   /* plate clock (us) at the start of the current frame */
static Touch g_touch;
static Link g_link;
static Control g_ctl;

/* ---------------------------------------------------------------------- clock, servos ---- */
static void servo_apply_staged(void) {
  /* Called right after a frame starts, while both pulses are high (>= SERVO_PULSE_MIN_US):
   * the new widths end this frame's pulses (real hardware double-buffers OCR1x to the next
   * frame; simavr 1.6 applies them at once and would emit a glitch pulse if OCR1x grew
   * after the pin fell -- writing during the pulse avoids both differences). */
  OCR1A = (uint16_t)(g_ctl.staged_ticks[0] - 1);
  OCR1B = (uint16_t)(g_ctl.staged_ticks[1] - 1);
  plate_diag.pulse_ticks[0] = g_ctl.staged_ticks[0];
  plate_diag.pulse_ticks[1] = g_ctl.staged_ticks[1];
}

static void send_pos(void);

/* Count a new frame when Timer1 overflowed (here or inside now_us()). */
static void clock_poll(void) {
  if (!(TIFR1 & (1 << TOV1)))
    return;
  TIFR1 = (1 << TOV1);
  g_frame_base_us += SERVO_FRAME_US;
  plate_diag.frames++;
  servo_apply_staged();
}

/* The plate clock in microseconds (wraps at 2^32). */
static uint32_t now_us(void) {
  uint16_t t = TCNT1;
  if (TIFR1 & (1 << TOV1)) {   /* the frame ended around the read: count it, read again */
    clock_poll();
    t = TCNT1;
  }
  return g_frame_base_us + t / SERVO_TICKS_PER_US;
}

/* urad -> pulse ticks through the direction sign, linkage ratio and servo gain. */
static int16_t tilt_to_ticks(int32_t tilt_urad, int8_t sign, int16_t centre_ticks) {
  int32_t prod = (int32_t)sign * tilt_urad * SERVO_GAIN_Q20;
  int32_t offset = (prod + (1L << (SERVO_GAIN_SHIFT - 1))) >> SERVO_GAIN_SHIFT;  /* round */
  int32_t ticks = centre_ticks + offset;
  if (ticks < SERVO_MIN_TICKS) ticks = SERVO_MIN_TICKS;
  if (ticks > SERVO_MAX_TICKS) ticks = SERVO_MAX_TICKS;
  return (int16_t)ticks;
}

static int32_t clamp_tilt(int32_t v, int32_t limit) {
  if (v > limit) { plate_diag.clamped++; return limit; }
  if (v < -limit) { plate_diag.clamped++; return -limit; }
  return v;
}

static void stage_tilt(int32_t tx_urad, int32_t ty_urad) {
  g_ctl.staged_ticks[0] = tilt_to_ticks(clamp_tilt(tx_urad, TILT_X_LIMIT_URAD), SERVO_X_SIGN,
                                        SERVO_X_CENTRE_TICKS);
  g_ctl.staged_ticks[1] = tilt_to_ticks(clamp_tilt(ty_urad, TILT_Y_LIMIT_URAD), SERVO_Y_SIGN,
                                        SERVO_Y_CENTRE_TICKS);
}

static void servo_init(void) {
  stage_tilt(0, 0);
  DDRB |= (1 << DDB1) | (1 << DDB2);              /* D9 = OC1A, D10 = OC1B */
  ICR1 = SERVO_FRAME_TICKS - 1;                   /* TOP before the clock starts */
  OCR1A = (uint16_t)(g_ctl.staged_ticks[0] - 1);
  OCR1B = (uint16_t)(g_ctl.staged_ticks[1] - 1);
  TCCR1A = (1 << COM1A1) | (1 << COM1B1) | (1 << WGM11);  /* non-inverting, mode 14 ... */
  TCCR1B = (1 << WGM13) | (1 << WGM12) | (1 << CS11);     /* ... fast PWM TOP=ICR1, clk/8 */
  plate_diag.pulse_ticks[0] = g_ctl.staged_ticks[0];
  plate_diag.pulse_ticks[1] = g_ctl.staged_ticks[1];
}

/* -------------------------------------------------------------------------- transmit ---- */
static uint8_t tx_free(void) {
  return (uint8_t)(PLATE_TX_BUFFER_BYTES - 1 - (uint8_t)(g_link.tx_head - g_link.tx_tail));
}

static void tx_poll(void) {
  if (g_link.tx_head != g_link.tx_tail && (UCSR0A & (1 << UDRE0))) {
    UDR0 = (uint8_t)g_link.tx[g_link.tx_tail];
    g_link.tx_tail++;
  }
}

/* Line builder: BODY in g_out, then framed into the ring as `$BODY*HH\n` (whole or not at all). */
struct Out {
  char body[PLATE_MAX_LINE_BYTES - 5];   /* BODY of the longest line ('$', '*HH\n' aside) */
  uint8_t len;
};
static Out g_out;        /* HELLO and ERR lines (built in one step) */
static Out g_pos_out;    /* the POS line (built over several steps) */
static Out *g_dst = &g_out;

static void out_char(char c) {
  if (g_dst->len < sizeof(g_dst->body))
    g_dst->body[g_dst->len++] = c;
  else
    g_dst->len = sizeof(g_dst->body) + 1;   /* too long: out_send refuses it */
}

/* A string from flash (PSTR): keeps the texts out of RAM. */
static void out_str_P(const char *s) {
  for (char c = (char)pgm_read_byte(s); c; c = (char)pgm_read_byte(++s))
    out_char(c);
}

static const uint32_t POW10[] PROGMEM = {
  1000000000UL, 100000000UL, 10000000UL, 1000000UL, 100000UL, 10000UL, 1000UL, 100UL, 10UL, 1UL
};

/* Decimal digits by subtraction (no 32-bit division: a short main-loop pass). */
static void out_u32(uint32_t v) {
  uint8_t started = 0;
  for (uint8_t i = 0; i < sizeof(POW10) / sizeof(POW10[0]); i++) {
    uint32_t p = pgm_read_dword(&POW10[i]);
    char d = '0';
    while (v >= p) { v -= p; d++; }
    if (d != '0' || started || p == 1) { out_char(d); started = 1; }
  }
}

static void out_i32(int32_t v) {
  if (v < 0) { out_char('-'); out_u32((uint32_t)(-(v + 1)) + 1U); }
  else out_u32((uint32_t)v);
}

static char hex_digit(uint8_t v) { return (char)(v < 10 ? '0' + v : 'A' + v - 10); }

/* Frame o as a line into the transmit ring; returns 1 if queued. */
static uint8_t out_send(Out &o) {
  uint8_t total = (uint8_t)(o.len + 5);   /* '$' body '*' H H '\n' */
  if (total > PLATE_MAX_LINE_BYTES || tx_free() < total) {
    o.len = 0;
    plate_diag.tx_dropped++;
    return 0;
  }
  uint8_t sum = 0;
  uint8_t h = g_link.tx_head;
  g_link.tx[h++] = '$';
  for (uint8_t i = 0; i < o.len; i++) {
    sum ^= (uint8_t)o.body[i];
    g_link.tx[h++] = o.body[i];
  }
  o.len = 0;
  char frame[4] = {'*', hex_digit(sum >> 4), hex_digit(sum & 15), '\n'};
  for (uint8_t i = 0; i < 4; i++)
    g_link.tx[h++] = frame[i];
  g_link.tx_head = h;
  return 1;
}

/* A POS line is formatted over several main-loop steps (each number's decimal conversion is a
 * few hundred cycles), so that the receiver is still polled often enough. The values are
 * latched when the line is requested. */
struct PosJob {
  uint8_t stage;            /* 0: none pending, else the next step */
  uint8_t touch;
  uint16_t ack;
  uint32_t t_us;
  int32_t x_um, y_um;
};
static PosJob g_pos;

static void send_pos(void) {
  g_pos.ack = g_ctl.ack;
  g_pos.t_us = g_touch.t_us;
  g_pos.touch = g_touch.touch && !plate_diag.sensor_fault;
  g_pos.x_um = g_pos.touch ? g_touch.x_um : 0;
  g_pos.y_um = g_pos.touch ? g_touch.y_um : 0;
  g_pos.stage = 1;
}

static void pos_poll(void) {
  if (!g_pos.stage)
    return;
  g_dst = &g_pos_out;
  switch (g_pos.stage) {
    case 1:
      g_pos_out.len = 0;
      out_str_P(PSTR("POS,"));
      out_u32(g_pos.ack);
      out_char(',');
      break;
    case 2:
      out_u32(g_pos.t_us);
      out_char(',');
      break;
    case 3:
      out_i32(g_pos.x_um);
      out_char(',');
      break;
    case 4:
      out_i32(g_pos.y_um);
      out_char(',');
      out_char(g_pos.touch ? '1' : '0');
      break;
    default:
      g_pos.stage = 0;
      if (out_send(g_pos_out))
        plate_diag.pos_sent++;
      g_dst = &g_out;
      return;
  }
  g_pos.stage++;
  g_dst = &g_out;
}

/* The HELLO answer is a constant: framed at compile time (its checksum by a constexpr
 * function), copied from flash into the transmit ring in one short loop. */
#define HELLO_BODY "HELLO," PLATE_STR(PLATE_PROTOCOL_VERSION) "," PLATE_FIRMWARE_ID
constexpr uint8_t xor_of(const char *s) { return *s ? (uint8_t)(*s ^ xor_of(s + 1)) : 0; }
constexpr char hex_of(uint8_t v) { return (char)(v < 10 ? '0' + v : 'A' + v - 10); }
static const uint8_t HELLO_SUM = xor_of(HELLO_BODY);
static_assert(sizeof(HELLO_BODY) - 1 + 5 <= PLATE_MAX_LINE_BYTES, "HELLO line too long");

static void send_hello(void) {
  static const char body[] PROGMEM = HELLO_BODY;
  const uint8_t n = sizeof(body) - 1;
  if (tx_free() < n + 5) {
    plate_diag.tx_dropped++;
    return;
  }
  uint8_t h = g_link.tx_head;
  g_link.tx[h++] = '$';
  for (uint8_t i = 0; i < n; i++)
    g_link.tx[h++] = (char)pgm_read_byte(&body[i]);
  g_link.tx[h++] = '*';
  g_link.tx[h++] = hex_of(HELLO_SUM >> 4);
  g_link.tx[h++] = hex_of(HELLO_SUM & 15);
  g_link.tx[h++] = '\n';
  g_link.tx_head = h;
}

static void send_err(uint16_t code) {
  g_out.len = 0;
  out_str_P(PSTR("ERR,"));
  out_u32(code);
  out_char(',');
  if (code == PLATE_ERR_TOUCH_X_OPEN) out_str_P(PSTR("touch screen X layer open (continuity check)"));
  else out_str_P(PSTR("touch screen Y layer open (continuity check)"));
  if (out_send(g_out))
    plate_diag.err_sent++;
}

/* --------------------------------------------------------------------------- receive ---- */
static void discard(uint8_t reason) { plate_diag.discards[reason]++; }

static int8_t hex_value(char c) {
  if (c >= '0' && c <= '9') return (int8_t)(c - '0');
  if (c >= 'A' && c <= 'F') return (int8_t)(c - 'A' + 10);
  return -1;   /* lower case is rejected, as protocol.py does */
}

/* Parse `-?[0-9]+` in s[0..n); returns 0 if not an integer. *out saturates beyond
 * MAX_ABS_FIELD (any value that large is out of range for every field). */
static uint8_t parse_int(const char *s, uint8_t n, int32_t *out) {
  uint8_t i = 0, neg = 0;
  if (n > 0 && s[0] == '-') { neg = 1; i = 1; }
  if (i >= n) return 0;
  int32_t v = 0;
  for (; i < n; i++) {
    if (s[i] < '0' || s[i] > '9') return 0;
    if (v <= MAX_ABS_FIELD) v = (v << 3) + (v << 1) + (s[i] - '0');   /* v*10: no __mulsi3 */
  }
  if (v > MAX_ABS_FIELD) v = MAX_ABS_FIELD + 1;
  *out = neg ? -v : v;
  return 1;
}

static void apply_cmd(int32_t seq, int32_t tx, int32_t ty) {
  uint32_t now = now_us();
  plate_diag.cmds++;
  g_ctl.last_cmd_us = now;
  g_ctl.watchdog_armed = 1;
  if (!plate_diag.sensor_fault)
    stage_tilt(tx, ty);
  uint8_t resend = g_ctl.have_cmd && (uint16_t)seq == g_ctl.ack;
  if (resend) {
    plate_diag.resends++;
#if PLATE_TIMING == PLATE_TIMING_LOCKSTEP
    if (!g_ctl.answer_due)
      send_pos();           /* the same ack, a fresh reading, no new control period */
#endif
    return;
  }
  g_ctl.ack = (uint16_t)seq;
  g_ctl.have_cmd = 1;
#if PLATE_TIMING == PLATE_TIMING_LOCKSTEP
  g_ctl.answer_due = 1;     /* answered when the tilt is applied: the next frame start */
  g_ctl.answer_frame = plate_diag.frames + 1;   /* (now_us() above counted any frame begun) */
#endif
}

/* A received line is validated exactly as protocol.py's parse_line(line, TO_PLATE) does, in
 * the same order of checks, then acted on -- over several main-loop steps (framing and type,
 * then one integer field per step, then the action), so that each step stays short. Most of
 * the scanning (checksum, '*' and ',' positions, non-ASCII bytes) was done as the bytes came. */
enum LineKind : uint8_t { KIND_HELLO, KIND_LEVEL, KIND_CMD };
struct LineJob {
  uint8_t step;                        /* 0: framing and type; 1..want: field; then act */
  uint8_t kind, want;
  uint8_t start[LINE_COMMAS + 1], flen[LINE_COMMAS + 1];
  int32_t v[LINE_COMMAS];
};
static LineJob g_job;

/* Framing, checksum, type and field count; returns 0 when the line was discarded. */
static uint8_t line_check(const Line &ln) {
  const char *s = ln.text;
  uint8_t len = ln.len;
  if (len > 0 && s[len - 1] == '\r')
    len--;
  if (len == 0 || s[0] != '$') { discard(DISCARD_NO_DOLLAR); return 0; }
  int8_t star = ln.star;
  if (star < 0 || (int16_t)len - star != 3) { discard(DISCARD_BAD_CHECKSUM); return 0; }
  int8_t h1 = hex_value(s[star + 1]), h2 = hex_value(s[star + 2]);
  if (h1 < 0 || h2 < 0 || (uint8_t)((h1 << 4) | h2) != ln.xor_before_star) {
    discard(DISCARD_BAD_CHECKSUM);
    return 0;
  }
  /* The body s[1..star) must be ASCII (protocol.py: else an unknown type). A ',' after the
   * star cannot be there: the two hex digits passed. */
  if (ln.last_non_ascii >= 0 && ln.last_non_ascii < star) { discard(DISCARD_UNKNOWN_TYPE); return 0; }
  uint8_t fields = (uint8_t)(ln.commas + 1);
  uint8_t kept = fields <= LINE_COMMAS + 1 ? fields : LINE_COMMAS + 1;
  for (uint8_t k = 0; k < kept; k++) {
    g_job.start[k] = k == 0 ? 1 : (uint8_t)(ln.comma_at[k - 1] + 1);
    uint8_t stop = (k + 1 < fields && k < LINE_COMMAS) ? ln.comma_at[k] : (uint8_t)star;
    g_job.flen[k] = (uint8_t)(stop - g_job.start[k]);
  }
  const char *type = s + g_job.start[0];
  uint8_t tlen = g_job.flen[0];
  if (tlen == 5 && !memcmp_P(type, PSTR("HELLO"), 5)) { g_job.kind = KIND_HELLO; g_job.want = 0; }
  else if (tlen == 5 && !memcmp_P(type, PSTR("LEVEL"), 5)) { g_job.kind = KIND_LEVEL; g_job.want = 0; }
  else if (tlen == 3 && !memcmp_P(type, PSTR("CMD"), 3)) { g_job.kind = KIND_CMD; g_job.want = 3; }
  else { discard(DISCARD_UNKNOWN_TYPE); return 0; }
  if (fields - 1 != g_job.want) { discard(DISCARD_FIELD_COUNT); return 0; }
  return 1;
}

/* The action of a valid line (all its fields integers). */
static void line_act(void) {
  const int32_t *v = g_job.v;
  if (g_job.kind == KIND_CMD && (v[0] < 0 || v[0] > (int32_t)SEQ_MAX || v[1] > MAX_ABS_FIELD ||
                                 v[1] < -MAX_ABS_FIELD || v[2] > MAX_ABS_FIELD ||
                                 v[2] < -MAX_ABS_FIELD)) {
    discard(DISCARD_OUT_OF_RANGE);
    return;
  }
  plate_diag.lines_ok++;
  if (g_job.kind == KIND_HELLO) {
    plate_diag.hellos++;
    send_hello();
  } else if (g_job.kind == KIND_LEVEL) {
    plate_diag.levels++;
    stage_tilt(0, 0);
  } else {
    apply_cmd(v[0], v[1], v[2]);
  }
}

static void line_clear(Line &ln) {
  ln.len = 0;
  ln.xor_all = 0;
  ln.xor_before_star = 0;
  ln.star = -1;
  ln.last_non_ascii = -1;
  ln.commas = 0;
}

/* Cut the byte stream into lines exactly as protocol.py's LineSplitter does. */
static void rx_byte(char c) {
  Line &ln = g_link.line[g_link.receiving];
  if (g_link.rx_overflow) {
    if (c == '\n') g_link.rx_overflow = 0;
    return;
  }
  if (c == '\n') {
    /* ln.len <= 80 bytes + '\n': a line of 81 bytes is too long. */
    if (ln.len + 1 > PLATE_MAX_LINE_BYTES) {
      discard(DISCARD_TOO_LONG);
      line_clear(ln);
    } else if (g_link.waiting) {
      plate_diag.rx_line_overruns++;
      line_clear(ln);
    } else {
      g_link.waiting = 1;                       /* handled by line_poll() */
      g_link.receiving ^= 1;
      line_clear(g_link.line[g_link.receiving]);
    }
    return;
  }
  if (ln.len >= PLATE_MAX_LINE_BYTES) {         /* 81 bytes and no '\n' yet */
    discard(DISCARD_TOO_LONG);
    line_clear(ln);
    g_link.rx_overflow = 1;
    return;
  }
  uint8_t i = ln.len;
  ln.text[ln.len++] = c;
  if (i == 0)
    return;                                     /* the '$' is not in the checksum */
  if (c == '*') { ln.star = (int8_t)i; ln.xor_before_star = ln.xor_all; }
  else if (c == ',') { if (ln.commas < LINE_COMMAS) ln.comma_at[ln.commas] = i; ln.commas++; }
  else if ((uint8_t)c >= 0x80) ln.last_non_ascii = (int8_t)i;
  ln.xor_all ^= (uint8_t)c;
}

/* Receive up to the USART's two buffered bytes; also keeps the longest gap between polls. */
static void rx_poll(void) {
  uint16_t tick = TCNT1, last = g_link.last_rx_poll_tick;
  uint16_t gap = tick >= last ? (uint16_t)(tick - last)
                              : (uint16_t)(tick + SERVO_FRAME_TICKS - last);
  g_link.last_rx_poll_tick = tick;
  if (gap > plate_diag.rx_gap_max_ticks)
    plate_diag.rx_gap_max_ticks = gap;
  for (uint8_t i = 0; i < 2; i++) {
    uint8_t status = UCSR0A;
    if (!(status & (1 << RXC0)))
      return;
    if (status & (1 << DOR0)) plate_diag.rx_overruns++;
    if (status & (1 << FE0)) plate_diag.rx_frame_errors++;
    rx_byte((char)UDR0);
  }
}

/* One step of handling the waiting line, if there is one. */
static void line_poll(void) {
  if (!g_link.waiting)
    return;
  const Line &ln = g_link.line[g_link.receiving ^ 1];
  uint8_t done = 0;
  if (g_job.step == 0) {
    done = !line_check(ln);
  } else if (g_job.step <= g_job.want) {
    uint8_t k = g_job.step;
    if (!parse_int(ln.text + g_job.start[k], g_job.flen[k], &g_job.v[k - 1])) {
      discard(DISCARD_NOT_INTEGER);
      done = 1;
    }
  } else {
    line_act();
    done = 1;
  }
  g_job.step++;
  if (done) {
    g_job.step = 0;
    g_link.waiting = 0;
  }
}

static void uart_init(void) {
  UBRR0 = UART_UBRR;
  UCSR0A = (1 << U2X0);
  UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);          /* 8N1 */
  UCSR0B = (1 << RXEN0) | (1 << TXEN0);
}

/* ------------------------------------------------------------------------ touch screen ---- */
static void touch_drive(uint8_t phase) {
  uint8_t ddr = pgm_read_byte(&PHASE_DEFS[phase].ddr);
  uint8_t port = pgm_read_byte(&PHASE_DEFS[phase].port);
  uint8_t channel = pgm_read_byte(&PHASE_DEFS[phase].channel);
  /* Undriven pins: inputs without pull-up (PORTC bit 0 first, then DDRC). */
  PORTC = (uint8_t)((PORTC & ~TOUCH_MASK) | port);
  DDRC = (uint8_t)((DDRC & ~TOUCH_MASK) | ddr);
  ADMUX = (uint8_t)((1 << REFS0) | channel);      /* AVcc reference */
}

static void touch_start_phase(uint8_t phase, uint32_t now) {
  uint8_t same_drive = phase == PHASE_Z2;         /* Z2 shares Z1's drive: no new settling */
  g_touch.phase = phase;
  g_touch.samples_left = TOUCH_SAMPLES;
  g_touch.sum[phase] = 0;
  touch_drive(phase);
  g_touch.settle_from_us = same_drive ? now - TOUCH_SETTLE_US : now;
}

/* Position: um from the plate centre = sign * (2*sum - N*(minus + plus)) * W / (2*N*(plus -
 * minus)), as one multiplication by a Q12 constant (no division in the main loop). */
#define AXIS_SHIFT 12
#define AXIS_GAIN_Q12(width_um, minus_edge, plus_edge) \
  ((int32_t)((double)(width_um) * (1L << AXIS_SHIFT) / \
             (2.0 * TOUCH_SAMPLES * ((plus_edge) - (minus_edge))) + 0.5))
static const int32_t X_GAIN_Q12 = AXIS_GAIN_Q12(SCREEN_X_UM, SCREEN_X_ADC_AT_MINUS_EDGE,
                                                SCREEN_X_ADC_AT_PLUS_EDGE);
static const int32_t Y_GAIN_Q12 = AXIS_GAIN_Q12(SCREEN_Y_UM, SCREEN_Y_ADC_AT_MINUS_EDGE,
                                                SCREEN_Y_ADC_AT_PLUS_EDGE);
static_assert(2.0 * TOUCH_SAMPLES * ADC_FULL_SCALE * SCREEN_X_UM * (1L << AXIS_SHIFT) /
              (2.0 * TOUCH_SAMPLES * (SCREEN_X_ADC_AT_PLUS_EDGE - SCREEN_X_ADC_AT_MINUS_EDGE))
              < 2147483647.0 &&
              2.0 * TOUCH_SAMPLES * ADC_FULL_SCALE * SCREEN_Y_UM * (1L << AXIS_SHIFT) /
              (2.0 * TOUCH_SAMPLES * (SCREEN_Y_ADC_AT_PLUS_EDGE - SCREEN_Y_ADC_AT_MINUS_EDGE))
              < 2147483647.0, "position arithmetic overflows int32");

static int32_t axis_um(uint16_t sum, int16_t minus_edge, int16_t plus_edge, int32_t gain_q12,
                       int8_t sign) {
  int32_t d = (int32_t)2 * sum - (int32_t)TOUCH_SAMPLES * (minus_edge + plus_edge);
  int32_t um = (d * gain_q12 + (1L << (AXIS_SHIFT - 1))) >> AXIS_SHIFT;   /* rounded */
  return sign * um;
}

static void touch_finish_reading(uint32_t now) {
  uint16_t x = g_touch.sum[PHASE_X], y = g_touch.sum[PHASE_Y];
  /* Pressure (Adafruit TouchScreen): rtouch = Rx * (1 - x/full) * (z2/z1 - 1) < threshold,
   * compared as Rx * (full - x) * (z2 - z1) < threshold * z1 * full on the averages (each
   * <= ADC_FULL_SCALE, so both sides fit in uint32; no division). */
  uint16_t xa = x >> TOUCH_SAMPLES_LOG2;
  uint16_t z1a = g_touch.sum[PHASE_Z1] >> TOUCH_SAMPLES_LOG2;
  uint16_t z2a = g_touch.sum[PHASE_Z2] >> TOUCH_SAMPLES_LOG2;
  uint8_t touch = 0;
  if (z1a >= TOUCH_Z1_MIN_COUNTS && z2a > z1a) {
    uint32_t lhs = (uint32_t)TOUCH_X_PLATE_OHM * (uint32_t)(ADC_FULL_SCALE - xa) *
                   (uint32_t)(z2a - z1a);
    uint32_t rhs = (uint32_t)TOUCH_RTOUCH_MAX_OHM * z1a * (uint32_t)ADC_FULL_SCALE;
    touch = lhs < rhs;
  }
  g_touch.touch = touch;
  if (touch) {
    g_touch.x_um = axis_um(x, SCREEN_X_ADC_AT_MINUS_EDGE, SCREEN_X_ADC_AT_PLUS_EDGE, X_GAIN_Q12,
                           SCREEN_X_SIGN);
    g_touch.y_um = axis_um(y, SCREEN_Y_ADC_AT_MINUS_EDGE, SCREEN_Y_ADC_AT_PLUS_EDGE, Y_GAIN_Q12,
                           SCREEN_Y_SIGN);
  }
  g_touch.t_us = now;
  plate_diag.readings++;
}

static void touch_continuity_result(void) {
  uint16_t full = (uint16_t)TOUCH_CONTINUITY_MIN_COUNTS * TOUCH_SAMPLES;
  uint16_t code = 0;
  if (g_touch.sum[PHASE_CONT_X] < full) code = PLATE_ERR_TOUCH_X_OPEN;
  else if (g_touch.sum[PHASE_CONT_Y] < full) code = PLATE_ERR_TOUCH_Y_OPEN;
  if (!code) {
    g_touch.check_failures = 0;
    plate_diag.sensor_fault = 0;
    return;
  }
  if (g_touch.check_failures < TOUCH_FAULT_CHECKS) g_touch.check_failures++;
  if (g_touch.check_failures >= TOUCH_FAULT_CHECKS && !plate_diag.sensor_fault) {
    plate_diag.sensor_fault = code;   /* the fault: level, report at once and then repeatedly */
    stage_tilt(0, 0);
    g_ctl.next_err_us = now_us();
  }
}

/* One step of the measurement state machine (never waits). */
static void touch_poll(uint32_t now) {
  if (g_touch.converting) {
    if (ADCSRA & (1 << ADSC))
      return;
    g_touch.converting = 0;
    g_touch.sum[g_touch.phase] += ADC;
    if (--g_touch.samples_left)
      return;
    uint8_t next = (uint8_t)(g_touch.phase + 1);
    if (next == PHASE_CONT_X) {
      touch_finish_reading(now);
      if (!g_touch.checking) next = PHASE_X;
    } else if (next == PHASES) {
      touch_continuity_result();
      next = PHASE_X;
    }
    if (next == PHASE_X) {
      g_touch.checking = 0;
      if (++g_touch.readings_to_check >= TOUCH_CONTINUITY_EVERY) {
        g_touch.readings_to_check = 0;
        g_touch.checking = 1;
      }
    }
    touch_start_phase(next, now);
    return;
  }
  if (now - g_touch.settle_from_us < TOUCH_SETTLE_US)
    return;
  ADCSRA |= (1 << ADSC);
  g_touch.converting = 1;
}

static void adc_init(void) {
  DIDR0 = TOUCH_MASK;                             /* analog pins: no digital input buffer */
  ADCSRA = (uint8_t)((1 << ADEN) | ADC_PRESCALER_BITS);
  g_touch.checking = 1;                           /* check the layers at once after reset */
  touch_start_phase(PHASE_X, now_us());
}

/* ----------------------------------------------------------------------------- main ---- */
static void control_poll(uint32_t now) {
#if PLATE_TIMING == PLATE_TIMING_LOCKSTEP
  /* The answer goes out once the frame that applies the CMD's tilt has started, wherever that
   * frame was counted (also inside now_us(), e.g. while a line was being handled). */
  if (g_ctl.answer_due && (int32_t)(plate_diag.frames - g_ctl.answer_frame) >= 0) {
    g_ctl.answer_due = 0;
    send_pos();
  }
#else
  if ((int32_t)(now - g_ctl.next_stream_us) >= 0) {
    send_pos();
    g_ctl.next_stream_us += STREAM_PERIOD_US;
    if ((int32_t)(now - g_ctl.next_stream_us) >= 0)   /* fell behind: resynchronise */
      g_ctl.next_stream_us = now + STREAM_PERIOD_US;
  }
#endif
  if (g_ctl.watchdog_armed && (int32_t)(now - g_ctl.last_cmd_us) >= (int32_t)WATCHDOG_TRIP_US) {
    g_ctl.watchdog_armed = 0;
    plate_diag.watchdog_trips++;
    stage_tilt(0, 0);
  }
  if (plate_diag.sensor_fault && (int32_t)(now - g_ctl.next_err_us) >= 0) {
    send_err(plate_diag.sensor_fault);
    g_ctl.next_err_us = now + PLATE_ERR_REPEAT_US;
  }
}

int main(void) {
  plate_diag.magic = PLATE_DIAG_MAGIC;
  plate_diag.layout = PLATE_DIAG_LAYOUT;
  plate_diag.size = sizeof(PlateDiag);
  g_ctl.ack = ACK_NONE;
  servo_init();
  uart_init();
  adc_init();
  g_ctl.next_stream_us = now_us() + STREAM_PERIOD_US;
  g_link.last_rx_poll_tick = TCNT1;
  line_clear(g_link.line[0]);
  line_clear(g_link.line[1]);
  /* Each step is short; the receiver is polled between any two of them (plate_diag.
   * rx_gap_max_ticks measures the longest gap). */
  for (;;) {
    rx_poll();
    clock_poll();
    uint32_t now = now_us();
    rx_poll();
    touch_poll(now);
    rx_poll();
    control_poll(now);
    rx_poll();
    line_poll();
    rx_poll();
    pos_poll();
    rx_poll();
    tx_poll();
  }
}
