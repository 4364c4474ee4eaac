/* The compiled kernel of the BDM-SNN (snnctl.snn.ckernel builds and loads it).
 *
 * Functions, each over the networks b0 <= b < b1 of a batch (so that callers can run
 * disjoint ranges on several threads):
 *
 *   bdm_decide       one first-spike decision of the reduced network of snnctl.snn.bdm._Kernel
 *                    (visit count, exploration std, plastic current, LIF steps, readout, noise
 *                    position), each network until its own decision is over;
 *   rule_accumulate  the decision's STDP folded into the eligibility (SnnctlRSTDP);
 *   rule_settle_pending / rule_reward_td
 *                    the TD error of the pending rewards, the critic update, the release;
 *   rule_release     dopamine and the bounded weight change (baselines without a critic).
 *
 * Every floating-point operation is the one the NumPy implementation in bdm.py / rstdp.py
 * performs, in the same order and precision (float32, or float64 where NumPy works in
 * float64), so the results are bit-identical to it. The file must be compiled without
 * floating-point contraction (-ffp-contract=off: a fused multiply-add rounds once) and
 * without -ffast-math.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_COLS 64
#define MAX_ACTIONS 8
#define MAX_PROJ 4

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the spike bit-packing assumes a little-endian machine (the NumPy kernel runs instead)"
#endif

/* Four floats: GCC/Clang vector extension (SSE / NEON), IEEE float adds lane by lane. */
typedef float v4f __attribute__((vector_size(16)));

typedef struct {
    int64_t T;            /* horizon: steps of a decision at most */
    int64_t Mx;           /* kernel columns (incl. pattern columns) */
    int64_t na;           /* actions */
    int64_t ns;           /* states */
    int64_t min_pm_step;  /* first step a PM spike is looked for */
    int64_t feedback;     /* steps run after the first PM spike */
    int64_t ngroups;      /* columns whose input is read from a table */
    const int64_t *g_j0, *g_j1, *g_pc, *g_off;
    const float *luts;
    int64_t W;            /* padded column count: 20, 24, 32 or MAX_COLS */
    const float *Wp;      /* (Mx, W) row-major: pre, post (columns >= Mx zero) */
    const float *C0p;     /* (W,) constant current (0 beyond Mx) */
    const uint8_t *dl_on; /* (T,) DLPFC train */
    const int64_t *pm;    /* (na,) PM columns */
    /* LIF (NumpyLIF.step) */
    float a, thr, v_reset, v_rest, v_floor;
    double gain;
    int64_t plain, has_floor;
    /* noise */
    const float *table, *ties;
    int64_t table_size, window;
    /* plastic projections */
    int64_t nproj;
    int64_t p_S[MAX_PROJ], p_k[MAX_PROJ];
    const int64_t *p_syn[MAX_PROJ];  /* (ns, k) synapse of each state's plastic inputs */
    const int64_t *p_cols[MAX_PROJ]; /* (k,) their kernel columns */
    float p_sign[MAX_PROJ];
} Spec;

/* The rule's buffers and constants (SnnctlRSTDP). */
typedef struct {
    int64_t ns, S, nproj;
    float *V, *pending, *dopamine, *elig;
    uint8_t *has_pending, *has_decision;
    int64_t *last_state;
    float one_minus_g, g, rate, decay, lr;
    float *weights[MAX_PROJ];
    int64_t p_S[MAX_PROJ], p_off[MAX_PROJ];
    float p_sign[MAX_PROJ], p_wmin[MAX_PROJ], p_wmax[MAX_PROJ];
} RuleSpec;

/* i modulo n in [0, n) for any sign of i (C's % keeps the sign of i). */
static int64_t wrap(int64_t i, int64_t n) { return ((i % n) + n) % n; }

/* One network's decision (the body of bdm_decide). W is the padded column count (a constant
 * at each call site, so that the compiler unrolls and vectorises the column loops); columns
 * Mx..W-1 have no weights, no current and never fire. Returns the steps run. */
static inline int64_t run_network(const Spec *k, const int64_t W, int64_t b, int64_t st,
                                  float sigma, int use_noise, float *const *weights,
                                  int64_t *pos, uint8_t *Rb, int64_t *action,
                                  uint8_t *silent)
{
    const int64_t T = k->T, Mx = k->Mx, na = k->na;
    float v[MAX_COLS], cur[MAX_COLS], P[MAX_COLS], cn[MAX_ACTIONS];
    uint8_t spk[MAX_COLS + 8];
    memset(spk, 0, sizeof spk);   /* (read 8 at a time; columns >= W stay 0) */
    uint64_t fired = 0;                     /* the previous step's spiking columns (bits) */
    /* plastic current of the state's striatal columns (0 elsewhere) */
    for (int64_t j = 0; j < W; j++)
        P[j] = 0.0f;
    for (int64_t p = 0; p < k->nproj; p++) {
        const int64_t kp = k->p_k[p];
        const float *w = weights[p] + b * k->p_S[p];
        for (int64_t i = 0; i < kp; i++)
            P[k->p_cols[p][i]] = w[k->p_syn[p][st * kp + i]] * k->p_sign[p];
    }
    for (int64_t j = 0; j < W; j++)
        v[j] = 0.0f;
    const int64_t pb = pos[b];
    /* this decision's noise window: one contiguous run of the table unless it wraps */
    const float *noise = NULL;
    if (use_noise && pb >= 0 && pb + T * na <= k->table_size)
        noise = k->table + pb;
    const float thr = k->thr, v_reset = k->v_reset;
    const float floor_ = k->has_floor ? k->v_floor : -INFINITY;   /* -inf: no floor */
    int64_t f = -1, n = T;
    for (int64_t t = 0; t < T; t++) {
        /* constant current plus exploration noise of the action columns (0 + noise) */
        for (int64_t a = 0; a < na; a++)
            cn[a] = use_noise ? k->C0p[a] + (noise != NULL ? noise[t * na + a]
                                             : k->table[wrap(pb + t * na + a, k->table_size)])
                                            * sigma
                              : k->C0p[a];
        if (t == 0) {
            for (int64_t j = 0; j < W; j++)
                cur[j] = k->C0p[j];
            for (int64_t a = 0; a < na; a++)
                cur[a] = cn[a];
        } else {
            float acc[MAX_COLS];
            for (int64_t j = 0; j < W; j++)
                acc[j] = 0.0f;
            for (uint64_t m = fired; m != 0; m &= m - 1) {     /* each spiking column */
                const float *row = k->Wp + __builtin_ctzll(m) * W;
                for (int64_t j = 0; j < W; j += 4) {   /* exact sums (checked by _Kernel) */
                    v4f x, y;
                    memcpy(&x, acc + j, sizeof x);
                    memcpy(&y, row + j, sizeof y);
                    x += y;
                    memcpy(acc + j, &x, sizeof x);
                }
            }
            for (int64_t g = 0; g < k->ngroups; g++) {
                const float val = k->luts[k->g_off[g] + (int64_t)acc[k->g_pc[g]]];
                for (int64_t j = k->g_j0[g]; j < k->g_j1[g]; j++)
                    acc[j] = val;
            }
            for (int64_t j = 0; j < W; j++)
                cur[j] = acc[j] + k->C0p[j];
            for (int64_t a = 0; a < na; a++)
                cur[a] = acc[a] + cn[a];
            if (k->dl_on[t - 1])
                for (int64_t j = 0; j < W; j++)
                    cur[j] = cur[j] + P[j];
        }
        /* LIF (NumpyLIF.step): float32 leak, float64 sum of the input, rounded once */
        if (k->plain && k->v_rest == 0.0f) {
            for (int64_t j = 0; j < W; j++)
                v[j] = v[j] + cur[j];
        } else if (k->v_rest == 0.0f) {
            for (int64_t j = 0; j < W; j++)
                v[j] = (float)((double)cur[j] * k->gain + (double)(v[j] * k->a));
        } else {
            for (int64_t j = 0; j < W; j++)
                v[j] = (float)((double)cur[j] * k->gain
                               + (double)((v[j] - k->v_rest) * k->a + k->v_rest));
        }
        for (int64_t j = 0; j < W; j++) {        /* threshold, reset, floor: branch-free */
            const int s = v[j] > thr;
            float x = s ? v_reset : v[j];
            x = x < floor_ ? floor_ : x;
            v[j] = x;
            spk[j] = (uint8_t)s;
        }
        /* the spike bytes (0/1) packed into bits, 8 columns per multiply: the product
         * moves byte i's bit to bit 56 + i (no two partial products overlap) */
        fired = 0;
        for (int64_t j = 0; j < W; j += 8) {
            uint64_t word;
            memcpy(&word, spk + j, sizeof word);
            fired |= ((word * 0x0102040810204080ULL) >> 56) << j;
        }
        memcpy(Rb + t * Mx, spk, (size_t)Mx);
        if (fired && f < 0 && t >= k->min_pm_step) {
            for (int64_t a = 0; a < na; a++)
                if (spk[k->pm[a]]) {
                    f = t;
                    break;
                }
        }
        if (f >= 0 && t + 1 >= f + 1 + k->feedback) {
            n = t + 1;
            break;
        }
    }
    /* readout: the first PM spike's action, ties (and a silent network) at random */
    int64_t best = 0;
    float best_val = 0.0f;
    for (int64_t a = 0; a < na; a++) {
        float c = 0.0f;
        if (f >= 0)
            c = (float)Rb[f * Mx + k->pm[a]];
        const float val = c + k->ties[wrap(pb + T * na + a, k->table_size)];
        if (a == 0 || val > best_val) {
            best = a;
            best_val = val;
        }
    }
    memset(Rb + n * Mx, 0, (size_t)((T - n) * Mx));   /* steps not run */
    action[b] = best;
    silent[b] = f < 0;
    pos[b] = wrap(pb + k->window, k->table_size);
    return n;
}

/* One decision of the networks b0 <= b < b1. Returns the largest step count of the range;
 * nothing is changed and it returns -1 if a visit count is outside the exploration table,
 * -2 if the network is too large, -3 if a state is out of range. */
int64_t bdm_decide(const Spec *k, int64_t b0, int64_t b1, const int64_t *state,
                   float *visits, const float *sigma_lut, int64_t sigma_len,
                   float *const *weights, int64_t *pos, uint8_t *R, int64_t *action,
                   int64_t *steps, uint8_t *silent)
{
    const int64_t T = k->T, Mx = k->Mx, ns = k->ns;
    int64_t n_run = 0;
    if (Mx > k->W || !(k->W == 20 || k->W == 24 || k->W == 32 || k->W == MAX_COLS)
        || k->na > MAX_ACTIONS
        || k->nproj > MAX_PROJ)
        return -2;
    for (int64_t b = b0; b < b1; b++)
        if (state[b] < 0 || state[b] >= ns)
            return -3;
    if (sigma_lut != NULL) {
        for (int64_t b = b0; b < b1; b++) {
            float vis = visits[b * ns + state[b]];
            if (!(vis >= 0.0f) || (int64_t)vis >= sigma_len)
                return -1;
        }
    }
    for (int64_t b = b0; b < b1; b++) {
        const int64_t st = state[b];
        float *vis = visits + b * ns + st;
        float sigma = 0.0f;
        if (sigma_lut != NULL)
            sigma = sigma_lut[(int64_t)*vis];
        *vis = *vis + 1.0f;
        uint8_t *Rb = R + b * T * Mx;         /* this network's (T, Mx) spikes */
        const int noise = sigma_lut != NULL;
        int64_t n;
        switch (k->W) {       /* one unrolled copy per padded width */
        case 20: n = run_network(k, 20, b, st, sigma, noise, weights, pos, Rb, action,
                                 silent); break;
        case 24: n = run_network(k, 24, b, st, sigma, noise, weights, pos, Rb, action,
                                 silent); break;
        case 32: n = run_network(k, 32, b, st, sigma, noise, weights, pos, Rb, action,
                                 silent); break;
        default: n = run_network(k, MAX_COLS, b, st, sigma, noise, weights, pos, Rb, action,
                                 silent); break;
        }
        steps[b] = n;
        if (n > n_run)
            n_run = n;
    }
    return n_run;
}

/* The constant arguments of rule_accumulate (SnnctlRSTDP's tables and buffers). */
typedef struct {
    int64_t k;                 /* synapses of the input state */
    const int64_t *post_cols;  /* (k,) their post-synaptic kernel columns */
    const int64_t *active;     /* (ns, k) their index into elig, per state */
    const float *G;            /* (T + 1, T) STDP weight of a post spike at t, by step count */
    int64_t T;
    const float *carry;        /* (T + 2,) eligibility decay over a decision, by step count */
    float *elig;               /* (B, S) */
    int64_t S;
    int64_t *last_state, *last_action;
    uint8_t *has_decision;
} AccSpec;

void rule_accumulate(const AccSpec *a, int64_t b0, int64_t b1, const int64_t *state,
                     const int64_t *steps, const int64_t *action, const uint8_t *R,
                     int64_t n_run, int64_t stride_t, int64_t stride_b)
{
    const int64_t T = a->T, k = a->k, S = a->S;
    for (int64_t b = b0; b < b1; b++) {
        const int64_t s = steps[b], st = state[b];
        const float c = a->carry[s < T + 1 ? s : T + 1];
        float *e = a->elig + b * S;
        for (int64_t i = 0; i < S; i++)
            e[i] = e[i] * c;
        const int64_t tn = s < n_run ? s : n_run;
        for (int64_t j = 0; j < k; j++) {
            const int64_t col = a->post_cols[j];
            double d = 0.0;
            for (int64_t t = 0; t < tn; t++)
                if (R[t * stride_t + b * stride_b + col])
                    d += (double)a->G[s * T + t];
            float *dst = e + a->active[st * k + j];
            *dst = *dst + (float)d;
        }
        a->last_state[b] = st;
        a->last_action[b] = action[b];
        a->has_decision[b] = 1;
    }
}

/* One row's release: dopamine d <- d*decay + release, then w <- clip(w + (d*lr*sign)*e). */
static void release_row(const RuleSpec *r, int64_t b, float release)
{
    const float d = r->dopamine[b] * r->decay + release;
    r->dopamine[b] = d;
    const float scale = d * r->lr;
    for (int64_t p = 0; p < r->nproj; p++) {
        float *w = r->weights[p] + b * r->p_S[p];
        const float *e = r->elig + b * r->S + r->p_off[p];
        const float sc = scale * r->p_sign[p];
        const float lo = r->p_wmin[p], hi = r->p_wmax[p];
        for (int64_t i = 0; i < r->p_S[p]; i++) {
            float x = w[i] + sc * e[i];
            x = x < lo ? lo : x;
            x = x > hi ? hi : x;
            w[i] = x;
        }
    }
}

/* One row's pending reward settled: the TD error of the critic V, the critic update, the
 * release. next_state < 0: terminal (V(s') = 0). */
static int64_t settle_row(const RuleSpec *r, int64_t b, int64_t next_state)
{
    float *Vb = r->V + b * r->ns;
    const int64_t ls = r->last_state[b];
    if (ls < 0 || ls >= r->ns)
        return 1;                      /* a corrupted last_state: left to the caller */
    const float vs = Vb[ls];
    float td = r->pending[b] * r->one_minus_g;
    if (next_state >= 0) {
        const int64_t nx = next_state > r->ns - 1 ? r->ns - 1 : next_state;
        td = td + Vb[nx] * r->g;
    }
    td = td - vs;
    Vb[ls] = vs + td * r->rate;
    r->has_pending[b] = 0;
    release_row(r, b, td);
    return 0;
}

/* The pending rewards of every row settled, the state of this decision being their s'
 * (the rule's forward pre-hook). */
int64_t rule_settle_pending(const RuleSpec *r, int64_t b0, int64_t b1,
                            const int64_t *next_state)
{
    int64_t bad = 0;
    for (int64_t b = b0; b < b1; b++)
        if (r->has_pending[b])
            bad += settle_row(r, b, next_state[b] < 0 ? 0 : next_state[b]);
    return bad;
}

/* A reward for the last decision (baseline "td"): kept until s' is known, settled at once
 * with V(s') = 0 where the episode terminated. mask/terminal may be NULL (all / none). */
int64_t rule_reward_td(const RuleSpec *r, int64_t b0, int64_t b1, const float *reward,
                       const uint8_t *mask, const uint8_t *terminal)
{
    int64_t bad = 0;
    for (int64_t b = b0; b < b1; b++) {
        if (r->has_decision[b] && (mask == NULL || mask[b])) {
            r->pending[b] = reward[b];
            r->has_pending[b] = 1;
        }
        if (terminal != NULL && terminal[b] && r->has_pending[b])
            bad += settle_row(r, b, -1);
    }
    return bad;
}

/* Releases without a critic (baselines "state" and "none"): rows where active[b]. */
void rule_release(const RuleSpec *r, int64_t b0, int64_t b1, const uint8_t *active,
                  const float *release)
{
    for (int64_t b = b0; b < b1; b++)
        if (active[b])
            release_row(r, b, release[b]);
}
