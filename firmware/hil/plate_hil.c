/*
 * plate_hil.c -- hardware-in-the-loop harness of the snnctl reference plate firmware.
 *
 * Loads a firmware ELF into simavr's ATmega328P at 16 MHz and co-simulates the board's
 * surroundings: a 4-wire resistive touch screen on A0..A3 (a resistor network solved for the
 * pins' drive states, with an RC settling of the sensed node), two servos on D9/D10 whose
 * pulse widths are measured from the pin edges to the cycle, and the serial line (bytes paced
 * at the UART's byte time). Whoever drives this program owns time: the AVR only runs inside a
 * RUN command, so a run is deterministic and as fast as the host machine allows.
 *
 * Usage: plate_hil [options] firmware.elf      (options: plate_hil --help)
 *
 * --- Message protocol (stdin -> stdout, ASCII lines, one command per line) -----------------
 * On start the harness prints one line
 *     READY f_cpu=<Hz> mcu=atmega328p elf=<path>
 * then reads commands. Cycles are absolute AVR cycles since reset (unsigned 64-bit decimal).
 *   BALL <x_m> <y_m> <touch>  the ball (plate axes, metres from the plate centre) and whether
 *                             it presses the screen (0/1); used from the current cycle on.
 *                             No answer.
 *   SEND <hex>                queue bytes (hex pairs) for the firmware's UART receiver; they
 *                             go out back to back, one per byte time, from the current cycle
 *                             (or when the previous ones are through). No answer.
 *   RUN <cycle> <stop>        run until the AVR cycle counter reaches <cycle> (or a few cycles
 *                             past: an instruction is not split); <stop> = 1: stop early right
 *                             after the cycle at which a '\n' sent by the firmware was complete
 *                             on the wire. Answers zero or more event lines, then END:
 *       T <cycle> <hh>            a byte the firmware sent, <cycle> = its stop bit's end
 *       P <ch> <rise> <width>     a servo pulse on channel ch (0 = D9/OC1A = x, 1 = D10/OC1B
 *                                 = y): rising-edge cycle and width in cycles (exact)
 *       END <cycle> <reason> <rx_pending> <rx_overruns>
 *                                 reason: until | newline | crashed | done; rx_pending = bytes
 *                                 queued by SEND not yet on the wire; rx_overruns = bytes a
 *                                 real ATmega328P would have lost (its 2-byte receive FIFO
 *                                 full when the next byte completed), counted since start
 *   PEEK <symbol> <nbytes>    answers `MEM <symbol> <addr> <hex>` with nbytes of the AVR's RAM
 *                             at the ELF data symbol (e.g. plate_diag)
 *   FAULT <name> <0|1>        screen faults: x_open, y_open (that layer's + lead is cut).
 *                             No answer.
 *   STACK                     answers `STACK <peak_bytes> <bss_end> <ramend>`: the most stack
 *                             the firmware has used since reset (bytes below RAMEND that are
 *                             no longer the paint STACK_PAINT written over the free RAM, from
 *                             the ELF's __bss_end up, before the firmware ran), the address
 *                             where the free RAM starts and the last RAM address
 *   QUIT                      exit 0 (so does end of input)
 * A malformed command gets `ERROR <what was wrong and what is allowed>` on stdout and the
 * harness exits with status 2. Nothing else is ever written to stdout (simavr's log goes to
 * stderr).
 *
 * --- simavr 1.6 pitfalls handled here ---------------------------------------------------
 * - Timer1 mode 14 (fast PWM, TOP = ICR1) is declared phase-correct in 1.6: OCR1x writes after
 *   the start are ignored. wgm_op[14] is patched to fast PWM before the firmware runs (the
 *   tests check that a changed command changes the measured pulses).
 * - vcc/avcc/aref are not in a plain ELF: set to VCC_MV by hand (else the ADC assumes 3.3 V).
 * - UART flags: POLL_SLEEP (usleep on idle status reads) and STDIO (prints every byte) are
 *   cleared.
 * - The default sleep callback sleeps on the wall clock: replaced by one that does not.
 * - Cycle timers return an absolute cycle. uart_pty is not used (not deterministic, and its
 *   stop signals the process).
 * - The DDR write IRQ fires before the register is written: its new value is taken from the
 *   IRQ, not from the port state.
 * - simavr counts 11 bits per 8N1 byte (it always adds a parity bit): its byte time is used
 *   for both directions, so both sides agree; baud-rate error is not simulated.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include <simavr/avr_adc.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_timer.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_time.h>

/* The board's wiring (pins of the screen) is the firmware's: its header. */
#include "../snnctl_plate/plate_config.h"

#define MCU_NAME "atmega328p"
#define VCC_MV 5000                 /* mV: Vcc = AVcc = AREF of the simulated board */
#define DATA_OFFSET 0x800000u       /* avr-gcc's offset of RAM addresses in the ELF */
#define SERVO_PORT 'B'
#define SERVO_X_PIN 1               /* PB1 = D9 = OC1A */
#define SERVO_Y_PIN 2               /* PB2 = D10 = OC1B */
#define SCREEN_PORT 'C'
#define TIMER1_MODE_FAST_PWM_ICR 14 /* WGM13:0 of fast PWM with TOP = ICR1 */
#define MAX_CMD_LINE 65536          /* bytes: longest command line accepted */
#define TX_QUEUE 4096               /* bytes sent by the firmware not yet on the wire */
#define NODES 6                     /* screen network: XP, XM, YP, YM, contact X, contact Y */
#define STACK_PAINT 0xA5            /* byte painted over the free RAM before the firmware runs */
#define BSS_END_SYMBOL "__bss_end"  /* avr-libc's end of static RAM (.data + .bss) */

enum { N_XP = 0, N_XM, N_YP, N_YM, N_CX, N_CY };

/* --- options (the TRUE screen of the simulated rig; defaults = the firmware's nominal) --- */
typedef struct {
	double f_cpu_hz;        /* CPU clock */
	double screen_x_m;      /* active width along the plate's x */
	double screen_y_m;      /* active height along the plate's y */
	double screen_sign_x;   /* +1: the X layer's X+ end is toward the plate's +x */
	double screen_sign_y;   /* +1: the Y layer's Y+ end is toward the plate's +y */
	double offset_x_m;      /* the screen centre's offset from the plate centre */
	double offset_y_m;
	double layer_x_ohm;     /* active X layer resistance (edge to edge) */
	double layer_y_ohm;
	double lead_ohm;        /* bus bar + cable, per end of a layer */
	double drive_ohm;       /* output resistance of a driven AVR pin */
	double pullup_ohm;      /* AVR internal pull-up */
	double leak_ohm;        /* leakage of every node to ground (a floating node reads 0 V) */
	double touch_ohm;       /* contact resistance of the pressing ball */
	double tau_us;          /* RC time constant of the screen nodes */
} options_t;

static options_t opt = {
	.f_cpu_hz = F_CPU, .screen_x_m = 0.22, .screen_y_m = 0.22,
	.screen_sign_x = SCREEN_X_SIGN, .screen_sign_y = SCREEN_Y_SIGN,
	.offset_x_m = 0.0, .offset_y_m = 0.0,
	.layer_x_ohm = 600.0, .layer_y_ohm = 600.0, .lead_ohm = 30.0, .drive_ohm = 25.0,
	.pullup_ohm = 35000.0, .leak_ohm = 1.0e8, .touch_ohm = 500.0, .tau_us = 10.0,
};

/* --- simulator state ------------------------------------------------------------------- */
static avr_t *avr;
static elf_firmware_t fw;
static avr_uart_t *uart0;
static avr_irq_t *uart_in_irq;
static avr_irq_t *adc_base_irq;

/* serial: firmware -> parent */
static struct { avr_cycle_count_t done; uint8_t byte; } txq[TX_QUEUE];
static unsigned txq_head, txq_len;
static avr_cycle_count_t tx_busy_until;
static int saw_newline;
/* serial: parent -> firmware */
static uint8_t *rxq;
static size_t rxq_len, rxq_pos, rxq_cap;
static int rx_feeding;
static avr_cycle_count_t rx_free_at;
static unsigned long long rx_overruns;
/* servos */
static int pin_level[2];
static avr_cycle_count_t pin_rise[2];
static int pin_seen_rise[2];
/* screen */
static double ball_x, ball_y;
static int ball_touch;
static int fault_x_open, fault_y_open;
static uint8_t scr_ddr, scr_port;
static double node_start_v[NODES], node_target_v[NODES];
static avr_cycle_count_t node_change_cycle;
static const int pin_bit[4] = {TOUCH_XP_BIT, TOUCH_XM_BIT, TOUCH_YP_BIT, TOUCH_YM_BIT};

static void fail(const char *fmt, ...) __attribute__((noreturn, format(printf, 1, 2)));
static void fail(const char *fmt, ...) {
	va_list ap;
	va_start(ap, fmt);
	fputs("ERROR ", stdout);
	vfprintf(stdout, fmt, ap);
	fputc('\n', stdout);
	fflush(stdout);
	va_end(ap);
	exit(2);
}

static void usage_fail(const char *fmt, ...) __attribute__((noreturn, format(printf, 1, 2)));
static void usage_fail(const char *fmt, ...) {
	va_list ap;
	va_start(ap, fmt);
	fputs("plate_hil: ", stderr);
	vfprintf(stderr, fmt, ap);
	fputc('\n', stderr);
	va_end(ap);
	exit(2);
}

static void log_to_stderr(avr_t *a, const int level, const char *format, va_list ap) {
	(void)a;
	if (level <= LOG_ERROR)   /* not simavr's warnings (e.g. OCR1x written before TCCR1B) */
		vfprintf(stderr, format, ap);
}

static void sleep_no_wall_clock(avr_t *a, avr_cycle_count_t how_long) {
	(void)a;
	(void)how_long;   /* simulated time jumps; no wall-clock sleep */
}

/* --- screen network ------------------------------------------------------------------ */
static double vcc_v(void) { return VCC_MV / 1000.0; }

static void stamp(double g[NODES][NODES], int a, int b, double r) {
	double c = 1.0 / r;
	g[a][a] += c; g[b][b] += c; g[a][b] -= c; g[b][a] -= c;
}

static void source(double g[NODES][NODES], double *i, int a, double r, double v) {
	g[a][a] += 1.0 / r;
	i[a] += v / r;
}

/* Node voltages (V) of the screen for port state (ddr, port) and the present ball. */
static void solve_screen(uint8_t ddr, uint8_t port, double v[NODES]) {
	double g[NODES][NODES] = {{0}}, cur[NODES] = {0};
	static const int pin_node[4] = {N_XP, N_XM, N_YP, N_YM};
	for (int k = 0; k < 4; k++) {
		int bit = pin_bit[k], node = pin_node[k];
		if (ddr & (1 << bit))
			source(g, cur, node, opt.drive_ohm, (port & (1 << bit)) ? vcc_v() : 0.0);
		else if (port & (1 << bit))
			source(g, cur, node, opt.pullup_ohm, vcc_v());
	}
	for (int n = 0; n < NODES; n++)
		source(g, cur, n, opt.leak_ohm, 0.0);
	/* Fractions along the layers from the - end (X-, Y-) to the + end. */
	double u = 0.5 + opt.screen_sign_x * (ball_x - opt.offset_x_m) / opt.screen_x_m;
	double w = 0.5 + opt.screen_sign_y * (ball_y - opt.offset_y_m) / opt.screen_y_m;
	double uc = u < 0 ? 0 : u > 1 ? 1 : u, wc = w < 0 ? 0 : w > 1 ? 1 : w;
	stamp(g, N_XM, N_CX, opt.lead_ohm + uc * opt.layer_x_ohm);
	if (!fault_x_open)
		stamp(g, N_CX, N_XP, opt.lead_ohm + (1 - uc) * opt.layer_x_ohm);
	stamp(g, N_YM, N_CY, opt.lead_ohm + wc * opt.layer_y_ohm);
	if (!fault_y_open)
		stamp(g, N_CY, N_YP, opt.lead_ohm + (1 - wc) * opt.layer_y_ohm);
	if (ball_touch && u >= 0 && u <= 1 && w >= 0 && w <= 1)
		stamp(g, N_CX, N_CY, opt.touch_ohm);
	/* Gaussian elimination with partial pivoting (G is symmetric positive definite). */
	for (int c = 0; c < NODES; c++) {
		int p = c;
		for (int r = c + 1; r < NODES; r++)
			if (fabs(g[r][c]) > fabs(g[p][c])) p = r;
		if (p != c) {
			for (int k = 0; k < NODES; k++) { double t = g[c][k]; g[c][k] = g[p][k]; g[p][k] = t; }
			double t = cur[c]; cur[c] = cur[p]; cur[p] = t;
		}
		for (int r = c + 1; r < NODES; r++) {
			double f = g[r][c] / g[c][c];
			for (int k = c; k < NODES; k++) g[r][k] -= f * g[c][k];
			cur[r] -= f * cur[c];
		}
	}
	for (int r = NODES - 1; r >= 0; r--) {
		double s = cur[r];
		for (int k = r + 1; k < NODES; k++) s -= g[r][k] * v[k];
		v[r] = s / g[r][r];
	}
}

static double tau_cycles(void) { return opt.tau_us * 1e-6 * opt.f_cpu_hz; }

static double node_now(int n, avr_cycle_count_t now) {
	double dt = (double)(now - node_change_cycle);
	double tau = tau_cycles();
	double k = tau > 0 ? exp(-dt / tau) : 0.0;
	return node_target_v[n] + (node_start_v[n] - node_target_v[n]) * k;
}

/* The screen's drive or the ball changed at the current cycle: new targets. */
static void screen_changed(uint8_t ddr, uint8_t port) {
	avr_cycle_count_t now = avr->cycle;
	for (int n = 0; n < NODES; n++)
		node_start_v[n] = node_now(n, now);
	node_change_cycle = now;
	scr_ddr = ddr;
	scr_port = port;
	solve_screen(ddr, port, node_target_v);
}

static void on_port_c_write(avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq; (void)param;
	screen_changed(scr_ddr, (uint8_t)value);
}

static void on_ddr_c_write(avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq; (void)param;
	/* raised before DDRC is written: the new value is the IRQ's */
	screen_changed((uint8_t)value, scr_port);
}

static void on_adc_trigger(avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq; (void)param;
	union { avr_adc_mux_t mux; uint32_t v; } e = { .v = value };
	if (e.mux.kind != ADC_MUX_SINGLE || e.mux.src > 7)
		return;
	int ch = e.mux.src, node = -1;
	static const int pin_node[4] = {N_XP, N_XM, N_YP, N_YM};
	for (int k = 0; k < 4; k++)
		if (pin_bit[k] == ch) node = pin_node[k];
	double mv = node < 0 ? 0.0 : node_now(node, avr->cycle) * 1000.0;
	if (mv < 0) mv = 0;
	if (mv > VCC_MV) mv = VCC_MV;
	avr_raise_irq(adc_base_irq + ADC_IRQ_ADC0 + ch, (uint32_t)lround(mv));
}

/* --- servos ---------------------------------------------------------------------------- */
static void on_servo_pin(avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq;
	int ch = (int)(intptr_t)param;
	int level = value & 1;
	if (level == pin_level[ch])
		return;
	pin_level[ch] = level;
	if (level) {
		pin_rise[ch] = avr->cycle;
		pin_seen_rise[ch] = 1;
	} else if (pin_seen_rise[ch]) {
		printf("P %d %llu %llu\n", ch, (unsigned long long)pin_rise[ch],
		       (unsigned long long)(avr->cycle - pin_rise[ch]));
	}
}

/* --- serial ---------------------------------------------------------------------------- */
static void on_uart_out(avr_irq_t *irq, uint32_t value, void *param) {
	(void)irq; (void)param;
	if (txq_len == TX_QUEUE)
		fail("firmware sent more than %d bytes within one byte time", TX_QUEUE);
	avr_cycle_count_t start = avr->cycle > tx_busy_until ? avr->cycle : tx_busy_until;
	tx_busy_until = start + uart0->cycles_per_byte;
	unsigned slot = (txq_head + txq_len) % TX_QUEUE;
	txq[slot].done = tx_busy_until;
	txq[slot].byte = (uint8_t)value;
	txq_len++;
}

static void flush_tx(void) {
	while (txq_len && txq[txq_head].done <= avr->cycle) {
		printf("T %llu %02x\n", (unsigned long long)txq[txq_head].done, txq[txq_head].byte);
		if (txq[txq_head].byte == '\n')
			saw_newline = 1;
		txq_head = (txq_head + 1) % TX_QUEUE;
		txq_len--;
	}
}

static avr_cycle_count_t feed_rx(avr_t *a, avr_cycle_count_t when, void *param) {
	(void)param;
	/* A real ATmega328P: the previous byte completed now; it is lost if the receive FIFO
	 * already held two unread bytes (simavr's FIFO is 64 deep and would keep it). */
	unsigned unread = (unsigned)(uart0->input.write - uart0->input.read) &
	                  (uart_fifo_fifo_size - 1);
	if (unread >= 3)
		rx_overruns++;
	avr_raise_irq(uart_in_irq, rxq[rxq_pos++]);
	rx_free_at = when + uart0->cycles_per_byte;
	(void)a;
	if (rxq_pos < rxq_len)
		return rx_free_at;
	rxq_pos = rxq_len = 0;
	rx_feeding = 0;
	return 0;
}

static int hexval(int c) {
	if (c >= '0' && c <= '9') return c - '0';
	if (c >= 'a' && c <= 'f') return c - 'a' + 10;
	if (c >= 'A' && c <= 'F') return c - 'A' + 10;
	return -1;
}

static void cmd_send(const char *hex) {
	size_t n = strlen(hex);
	if (n == 0 || n % 2)
		fail("SEND needs an even, non-zero number of hex digits; got %zu", n);
	if (rxq_len + n / 2 > rxq_cap) {
		rxq_cap = (rxq_len + n / 2) * 2;
		rxq = realloc(rxq, rxq_cap);
		if (!rxq) fail("out of memory");
	}
	for (size_t k = 0; k < n; k += 2) {
		int hi = hexval(hex[k]), lo = hexval(hex[k + 1]);
		if (hi < 0 || lo < 0)
			fail("SEND: '%c%c' is not a hex byte; allowed: 0-9, a-f, A-F", hex[k], hex[k + 1]);
		rxq[rxq_len++] = (uint8_t)(hi << 4 | lo);
	}
	if (!rx_feeding) {
		rx_feeding = 1;
		avr_cycle_count_t start = rx_free_at > avr->cycle ? rx_free_at : avr->cycle;
		avr_cycle_count_t delay = start - avr->cycle;
		avr_cycle_timer_register(avr, delay ? delay : 1, feed_rx, NULL);
	}
}

/* --- commands ------------------------------------------------------------------------ */
static double parse_double(const char *what, const char *s) {
	char *end;
	errno = 0;
	double v = strtod(s, &end);
	if (errno || end == s || *end || !isfinite(v))
		fail("%s=%s is not a finite number", what, s);
	return v;
}

static unsigned long long parse_u64(const char *what, const char *s) {
	char *end;
	errno = 0;
	if (*s == '-' || !*s)
		fail("%s=%s must be a non-negative integer", what, s);
	unsigned long long v = strtoull(s, &end, 10);
	if (errno || *end)
		fail("%s=%s must be a non-negative integer", what, s);
	return v;
}

static int parse_flag(const char *what, const char *s) {
	if (!strcmp(s, "0")) return 0;
	if (!strcmp(s, "1")) return 1;
	fail("%s=%s must be 0 or 1", what, s);
}

static void cmd_run(avr_cycle_count_t until, int stop_on_newline) {
	const char *reason = "until";
	saw_newline = 0;
	flush_tx();
	while (avr->cycle < until && !(stop_on_newline && saw_newline)) {
		int state = avr_run(avr);
		flush_tx();
		if (state == cpu_Done) { reason = "done"; break; }
		if (state == cpu_Crashed) { reason = "crashed"; break; }
	}
	if (stop_on_newline && saw_newline)
		reason = "newline";
	printf("END %llu %s %zu %llu\n", (unsigned long long)avr->cycle, reason,
	       rxq_len - rxq_pos, rx_overruns);
	fflush(stdout);
}

static void cmd_peek(const char *name, unsigned long long n) {
	for (uint32_t i = 0; i < fw.symbolcount; i++) {
		if (strcmp(fw.symbol[i]->symbol, name))
			continue;
		uint32_t addr = fw.symbol[i]->addr;
		if (addr < DATA_OFFSET || addr - DATA_OFFSET + n > (uint32_t)avr->ramend + 1)
			fail("PEEK %s: address 0x%x + %llu bytes is not in RAM (0x%x..0x%x)", name, addr, n,
			     DATA_OFFSET, DATA_OFFSET + avr->ramend);
		printf("MEM %s %u ", name, addr - DATA_OFFSET);
		for (unsigned long long k = 0; k < n; k++)
			printf("%02x", avr->data[addr - DATA_OFFSET + k]);
		printf("\n");
		fflush(stdout);
		return;
	}
	fail("PEEK: symbol '%s' is not in the ELF's symbol table", name);
}

static uint32_t symbol_ram_addr(const char *name) {
	for (uint32_t i = 0; i < fw.symbolcount; i++)
		if (!strcmp(fw.symbol[i]->symbol, name)) {
			uint32_t addr = fw.symbol[i]->addr;
			if (addr < DATA_OFFSET || addr - DATA_OFFSET > (uint32_t)avr->ramend)
				fail("symbol '%s' at 0x%x is not in RAM", name, addr);
			return addr - DATA_OFFSET;
		}
	fail("symbol '%s' is not in the ELF's symbol table", name);
}

/* Paint the free RAM (static end .. RAMEND) before the firmware runs (for STACK). */
static void paint_free_ram(void) {
	uint32_t from = symbol_ram_addr(BSS_END_SYMBOL);
	memset(avr->data + from, STACK_PAINT, (size_t)avr->ramend + 1 - from);
}

static void cmd_stack(void) {
	uint32_t from = symbol_ram_addr(BSS_END_SYMBOL);
	uint32_t low = from;
	while (low <= avr->ramend && avr->data[low] == STACK_PAINT)
		low++;
	printf("STACK %u %u %u\n", (unsigned)(avr->ramend + 1 - low), (unsigned)from,
	       (unsigned)avr->ramend);
	fflush(stdout);
}

static void handle(char *line) {
	char *argv[4];
	int argc = 0;
	for (char *tok = strtok(line, " \t\r\n"); tok; tok = strtok(NULL, " \t\r\n")) {
		if (argc == 4)
			fail("too many fields in command '%s...'; see the protocol in plate_hil.c", argv[0]);
		argv[argc++] = tok;
	}
	if (argc == 0)
		return;
	const char *c = argv[0];
#define NEED(k) do { if (argc != (k) + 1) \
	fail("%s takes %d argument(s), got %d", c, (k), argc - 1); } while (0)
	if (!strcmp(c, "BALL")) {
		NEED(3);
		ball_x = parse_double("x_m", argv[1]);
		ball_y = parse_double("y_m", argv[2]);
		ball_touch = parse_flag("touch", argv[3]);
		screen_changed(scr_ddr, scr_port);
	} else if (!strcmp(c, "SEND")) {
		NEED(1);
		cmd_send(argv[1]);
	} else if (!strcmp(c, "RUN")) {
		NEED(2);
		cmd_run(parse_u64("cycle", argv[1]), parse_flag("stop", argv[2]));
	} else if (!strcmp(c, "PEEK")) {
		NEED(2);
		unsigned long long n = parse_u64("nbytes", argv[2]);
		if (n == 0 || n > 2048)
			fail("PEEK nbytes=%llu must be 1..2048", n);
		cmd_peek(argv[1], n);
	} else if (!strcmp(c, "FAULT")) {
		NEED(2);
		int on = parse_flag("on", argv[2]);
		if (!strcmp(argv[1], "x_open")) fault_x_open = on;
		else if (!strcmp(argv[1], "y_open")) fault_y_open = on;
		else fail("FAULT name=%s is unknown; allowed: x_open, y_open", argv[1]);
		screen_changed(scr_ddr, scr_port);
	} else if (!strcmp(c, "STACK")) {
		NEED(0);
		cmd_stack();
	} else if (!strcmp(c, "QUIT")) {
		exit(0);
	} else {
		fail("unknown command '%s'; allowed: BALL, SEND, RUN, PEEK, FAULT, STACK, QUIT", c);
	}
#undef NEED
}

/* --- setup ------------------------------------------------------------------------- */
static avr_io_t *find_io(const char *kind, char name) {
	for (avr_io_t *io = avr->io_port; io; io = io->next) {
		if (strcmp(io->kind, kind))
			continue;
		if (!strcmp(kind, "timer") && ((avr_timer_t *)io)->name != name)
			continue;
		if (!strcmp(kind, "uart") && ((avr_uart_t *)io)->name != name)
			continue;
		return io;
	}
	return NULL;
}

static const struct { const char *name; double *value; int positive; const char *unit; } OPTS[] = {
	{"--f-cpu-hz", &opt.f_cpu_hz, 1, "Hz"},
	{"--screen-x-m", &opt.screen_x_m, 1, "m"},
	{"--screen-y-m", &opt.screen_y_m, 1, "m"},
	{"--screen-sign-x", &opt.screen_sign_x, 0, "+1/-1"},
	{"--screen-sign-y", &opt.screen_sign_y, 0, "+1/-1"},
	{"--offset-x-m", &opt.offset_x_m, 0, "m"},
	{"--offset-y-m", &opt.offset_y_m, 0, "m"},
	{"--layer-x-ohm", &opt.layer_x_ohm, 1, "ohm"},
	{"--layer-y-ohm", &opt.layer_y_ohm, 1, "ohm"},
	{"--lead-ohm", &opt.lead_ohm, 1, "ohm"},
	{"--drive-ohm", &opt.drive_ohm, 1, "ohm"},
	{"--pullup-ohm", &opt.pullup_ohm, 1, "ohm"},
	{"--leak-ohm", &opt.leak_ohm, 1, "ohm"},
	{"--touch-ohm", &opt.touch_ohm, 1, "ohm"},
	{"--tau-us", &opt.tau_us, 0, "us (>= 0)"},
};
#define N_OPTS (sizeof(OPTS) / sizeof(OPTS[0]))

static void usage(FILE *f) {
	fprintf(f, "usage: plate_hil [options] firmware.elf\noptions (the true simulated screen):\n");
	for (size_t k = 0; k < N_OPTS; k++)
		fprintf(f, "  %-18s <%s>  default %g\n", OPTS[k].name, OPTS[k].unit, *OPTS[k].value);
}

int main(int argc, char **argv) {
	const char *elf = NULL;
	for (int k = 1; k < argc; k++) {
		if (!strcmp(argv[k], "--help")) { usage(stdout); return 0; }
		if (argv[k][0] == '-' && argv[k][1] == '-') {
			size_t j;
			for (j = 0; j < N_OPTS; j++)
				if (!strcmp(argv[k], OPTS[j].name)) break;
			if (j == N_OPTS)
				usage_fail("unknown option %s (see plate_hil --help)", argv[k]);
			if (k + 1 >= argc)
				usage_fail("%s needs a value in %s", argv[k], OPTS[j].unit);
			char *end;
			double v = strtod(argv[k + 1], &end);
			if (end == argv[k + 1] || *end || !isfinite(v))
				usage_fail("%s=%s is not a finite number (%s)", argv[k], argv[k + 1], OPTS[j].unit);
			if (OPTS[j].positive && v <= 0)
				usage_fail("%s=%s must be > 0 (%s)", argv[k], argv[k + 1], OPTS[j].unit);
			if (!strcmp(OPTS[j].unit, "+1/-1") && v != 1.0 && v != -1.0)
				usage_fail("%s=%s must be +1 or -1", argv[k], argv[k + 1]);
			if (!strcmp(argv[k], "--tau-us") && v < 0)
				usage_fail("--tau-us=%s must be >= 0", argv[k + 1]);
			*OPTS[j].value = v;
			k++;
		} else if (!elf) {
			elf = argv[k];
		} else {
			usage_fail("more than one firmware given: '%s' and '%s'", elf, argv[k]);
		}
	}
	if (!elf)
		usage_fail("no firmware ELF given (usage: plate_hil [options] firmware.elf)");
	if (access(elf, R_OK) != 0)
		usage_fail("firmware ELF '%s' cannot be read: %s", elf, strerror(errno));

	avr_global_logger_set(log_to_stderr);
	memset(&fw, 0, sizeof(fw));
	if (elf_read_firmware(elf, &fw) != 0)
		usage_fail("'%s' is not a loadable AVR ELF", elf);
	avr = avr_make_mcu_by_name(MCU_NAME);
	if (!avr)
		usage_fail("simavr has no %s core", MCU_NAME);
	avr_init(avr);
	fw.frequency = (uint32_t)opt.f_cpu_hz;
	fw.vcc = fw.avcc = fw.aref = VCC_MV;
	avr_load_firmware(avr, &fw);
	avr->frequency = (uint32_t)opt.f_cpu_hz;
	avr->vcc = avr->avcc = avr->aref = VCC_MV;
	avr->sleep = sleep_no_wall_clock;
	avr->log = LOG_ERROR;
	paint_free_ram();

	/* simavr 1.6: Timer1 mode 14 is declared phase-correct; make it fast PWM, TOP = ICR1. */
	avr_timer_t *t1 = (avr_timer_t *)find_io("timer", '1');
	if (!t1)
		usage_fail("simavr's %s has no Timer1", MCU_NAME);
	t1->wgm_op[TIMER1_MODE_FAST_PWM_ICR] =
		(avr_timer_wgm_t){ .kind = avr_timer_wgm_fast_pwm, .top = avr_timer_wgm_reg_icr, .size = 16 };

	uart0 = (avr_uart_t *)find_io("uart", '0');
	if (!uart0)
		usage_fail("simavr's %s has no UART0", MCU_NAME);
	uint32_t flags = 0;   /* no POLL_SLEEP (wall-clock usleep), no STDIO (console echo) */
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
	uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
	                        on_uart_out, NULL);

	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(SERVO_PORT), SERVO_X_PIN),
	                        on_servo_pin, (void *)(intptr_t)0);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(SERVO_PORT), SERVO_Y_PIN),
	                        on_servo_pin, (void *)(intptr_t)1);

	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(SCREEN_PORT),
	                                      IOPORT_IRQ_REG_PORT), on_port_c_write, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(SCREEN_PORT),
	                                      IOPORT_IRQ_DIRECTION_ALL), on_ddr_c_write, NULL);
	adc_base_irq = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, 0);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
	                        on_adc_trigger, NULL);

	avr_ioport_state_t st;
	if (avr_ioctl(avr, AVR_IOCTL_IOPORT_GETSTATE(SCREEN_PORT), &st) == 0)
		screen_changed((uint8_t)st.ddr, (uint8_t)st.port);
	else
		screen_changed(0, 0);
	for (int n = 0; n < NODES; n++)
		node_start_v[n] = node_target_v[n];

	printf("READY f_cpu=%.0f mcu=%s elf=%s\n", opt.f_cpu_hz, MCU_NAME, elf);
	fflush(stdout);

	char *line = malloc(MAX_CMD_LINE);
	if (!line)
		usage_fail("out of memory");
	while (fgets(line, MAX_CMD_LINE, stdin)) {
		size_t n = strlen(line);
		if (n == MAX_CMD_LINE - 1 && line[n - 1] != '\n')
			fail("command line longer than %d bytes", MAX_CMD_LINE - 1);
		handle(line);
	}
	return 0;
}
