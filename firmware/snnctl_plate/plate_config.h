/*
 * plate_config.h -- every calibration and build constant of the snnctl reference plate
 * firmware (snnctl_plate.ino), with its unit. Nothing else in the firmware is a bare number.
 *
 * Board: Arduino Uno / Nano (ATmega328P, 16 MHz crystal).
 * Wiring (the HIL harness firmware/hil/plate_hil.c includes this header for the wiring only;
 * the *true* screen and servo constants of a simulated rig are the harness's own options):
 *   4-wire resistive screen  X+ = A0 (PC0), Y+ = A1 (PC1), X- = A2 (PC2), Y- = A3 (PC3)
 *   servo of the plate's x axis on D9  (PB1, OC1A)
 *   servo of the plate's y axis on D10 (PB2, OC1B)
 *   serial: the board's USB serial (USART0, D0/D1)
 *
 * Plain C preprocessor definitions (no C++), so that the C harness can include it. Every value
 * that a build may want to change is guarded by #ifndef: `make -C firmware` builds the timing
 * variants with -D overrides.
 *
 * Calibrating a rig: `snnctl-calibrate --url /dev/ttyACM0 --out DIR --header
 * firmware/snnctl_plate/plate_config.h` measures the screen, the servos' direction, gain and
 * trim, the command delay and the servo lag, and writes a host-side rig calibration (no
 * rebuild needed); it also prints the values of the constants below that make this firmware's
 * own calibration right. By hand (write the numbers here, rebuild, upload):
 *   1. SCREEN_*_ADC_AT_*_EDGE: put the ball on each edge of the active area; read the raw ADC
 *      average (a debug build, or the HIL harness for the simulated screen).
 *   2. SCREEN_*_SIGN: +1 if the raw reading grows toward the plate's +x (+y), else -1.
 *   3. SERVO_*_CENTRE_US: the pulse at which the plate is level (trim with a spirit level).
 *   4. SERVO_*_SIGN: +1 if a longer pulse tilts the plate so that the ball rolls toward +x (+y).
 *   5. SERVO_US_PER_RAD, LINKAGE_RATIO: from the servo's data sheet and the lever lengths.
 */
#ifndef SNNCTL_PLATE_CONFIG_H
#define SNNCTL_PLATE_CONFIG_H

/* ---------------------------------------------------------------- build / identity ---- */
#ifndef F_CPU
#define F_CPU 16000000UL                 /* Hz: CPU clock (the Arduino IDE passes its own) */
#endif

#define PLATE_PROTOCOL_VERSION 1         /* protocol v1 (rev 1.1), answered in HELLO */
#define PLATE_FIRMWARE_NAME "snnctl-plate"
#define PLATE_FIRMWARE_VERSION "1.0"     /* this firmware's version, in the HELLO id */

#define PLATE_TIMING_STREAMING 0         /* POS at PLATE_STREAM_RATE_HZ, acking the last CMD */
#define PLATE_TIMING_LOCKSTEP 1          /* one POS per CMD, at the next servo frame */
#ifndef PLATE_TIMING
#define PLATE_TIMING PLATE_TIMING_STREAMING   /* chosen at build time (no run-time switch) */
#endif

#ifndef PLATE_STREAM_RATE_HZ
#define PLATE_STREAM_RATE_HZ 50          /* Hz: POS lines per second when streaming (1..200) */
#endif

#define PLATE_WATCHDOG_US 500000UL       /* us: no CMD for this long and the plate is level
                                            (the first level pulse starts within it) */

/* ------------------------------------------------------------------------ serial ---- */
#define PLATE_BAUD 115200UL              /* bit/s, 8N1, double speed (U2X0): 2.1 % fast */
#define PLATE_MAX_LINE_BYTES 80          /* bytes: longest line, '$' to '\n' inclusive */
#define PLATE_TX_BUFFER_BYTES 256        /* bytes: transmit ring (3 longest lines; must be 256) */

/* ------------------------------------------------------------------- servo timer ---- */
#define SERVO_TIMER_PRESCALER 8          /* Timer1 clock = F_CPU / 8 = 2 MHz */
#define SERVO_TICKS_PER_US 2             /* Timer1 ticks per microsecond (0.5 us per tick) */
#define SERVO_FRAME_TICKS 40000U         /* ticks per servo frame: ICR1 = 39999 -> 50 Hz */
#define SERVO_FRAME_US 20000UL           /* us: one servo frame = one lock-step period */

/* ------------------------------------------------------------- servo calibration ---- */
#define SERVO_X_CENTRE_US 1500.0         /* us: pulse that levels the plate's x axis (trim) */
#define SERVO_Y_CENTRE_US 1500.0         /* us: pulse that levels the plate's y axis (trim) */
#define SERVO_US_PER_RAD 636.62          /* us of pulse per rad of servo horn (2000 us / pi) */
#define SERVO_X_SIGN (+1)                /* +1/-1: a longer pulse tilts the ball toward +x */
#define SERVO_Y_SIGN (-1)                /* +1/-1: y servo mounted mirrored */
#define LINKAGE_RATIO 3.0                /* rad of horn per rad of plate tilt (lever / horn) */
#define SERVO_PULSE_MIN_US 1000          /* us: the shortest pulse ever sent (safety) */
#define SERVO_PULSE_MAX_US 2000          /* us: the longest pulse ever sent (safety) */

#define TILT_X_LIMIT_URAD 100000L        /* urad: |plate tilt| limit on x (0.1 rad) */
#define TILT_Y_LIMIT_URAD 100000L        /* urad: |plate tilt| limit on y (0.1 rad) */

/* --------------------------------------------------------------- touch-screen wiring ---- */
#define TOUCH_XP_BIT 0                   /* PORTC bit (= ADC channel) of X+ : A0 */
#define TOUCH_YP_BIT 1                   /* PORTC bit (= ADC channel) of Y+ : A1 */
#define TOUCH_XM_BIT 2                   /* PORTC bit (= ADC channel) of X- : A2 */
#define TOUCH_YM_BIT 3                   /* PORTC bit (= ADC channel) of Y- : A3 */

/* ---------------------------------------------------------- touch-screen calibration ---- */
#define SCREEN_X_UM 220000L              /* um: active width along the plate's x axis */
#define SCREEN_Y_UM 220000L              /* um: active height along the plate's y axis */
#define SCREEN_X_ADC_AT_MINUS_EDGE 79    /* ADC counts (0..1023) at the screen's raw-low x end */
#define SCREEN_X_ADC_AT_PLUS_EDGE 943    /* ADC counts at the screen's raw-high x end */
#define SCREEN_Y_ADC_AT_MINUS_EDGE 79    /* ADC counts at the screen's raw-low y end */
#define SCREEN_Y_ADC_AT_PLUS_EDGE 943    /* ADC counts at the screen's raw-high y end */
#define SCREEN_X_SIGN (+1)               /* +1/-1: raw x grows toward the plate's +x */
#define SCREEN_Y_SIGN (-1)               /* +1/-1: raw y grows toward the plate's -y */
#define ADC_FULL_SCALE 1023              /* ADC counts at the reference (AVcc = 5 V) */
#define ADC_PRESCALER_BITS 7             /* ADPS2:0 = 111: ADC clock F_CPU / 128 = 125 kHz
                                            (10-bit accuracy needs 50..200 kHz); one
                                            conversion = 13 ADC clocks = 104 us */

#define TOUCH_X_PLATE_OHM 660            /* ohm: X layer resistance, X+ to X- (pressure) */
#define TOUCH_RTOUCH_MAX_OHM 2000        /* ohm: pressure threshold: a touch resistance above
                                            it (a light or no touch) is no touch */
#define TOUCH_Z1_MIN_COUNTS 8            /* ADC counts: smaller z1 is no touch (no current) */
#define TOUCH_SETTLE_US 100              /* us: wait after switching the driven layer before
                                            the first conversion (screen RC settling) */
#define TOUCH_SAMPLES_LOG2 2             /* 2^N conversions averaged per reading (N <= 3) */
#define TOUCH_CONTINUITY_EVERY 8         /* readings between two layer-continuity checks */
#define TOUCH_CONTINUITY_MIN_COUNTS 900  /* ADC counts: the undriven end of a layer whose other
                                            end is driven high reads at least this, else the
                                            layer is open (a sensor fault) */
#define TOUCH_FAULT_CHECKS 2             /* consecutive failed checks before the fault (ERR) */
#define PLATE_ERR_REPEAT_US 1000000UL    /* us: ERR repeated this often while a fault lasts */

/* ERR codes (`$ERR,code,text*HH`) */
#define PLATE_ERR_TOUCH_X_OPEN 1         /* X layer open (continuity check failed) */
#define PLATE_ERR_TOUCH_Y_OPEN 2         /* Y layer open */

#endif /* SNNCTL_PLATE_CONFIG_H */
