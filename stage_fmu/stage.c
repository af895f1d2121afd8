/*
 * stage.c -- the stagehil 6-DOF scan-stage plant as an FMI 2.0 co-simulation FMU.
 *
 * A linear continuous-time plant (rigid body with CoG offset + flexible modes, actuator and sensor
 * cross-coupling) discretised exactly with a zero-order hold: Phi = expm(A h), Gamma from the
 * augmented exponential expm([A B; 0 0] h), computed in this file (Pade 13 with scaling and
 * squaring) once per step size and kept in a small cache keyed by |h - h_c| <= H_REL_TOL * h.
 * Disturbances (floor vibration, motor force ripple, cable slab) and white sensor noise are
 * generated inside the FMU, deterministic for a given `seed`.
 *
 * Sizes, value references, names and default values come from the generated header
 * stage_params.h (written by services/stage/fmu_build.py from stage_fmu/stage.toml).
 *
 * Axis order everywhere: x, y, theta_z, z, theta_x, theta_y. State vector:
 *   x = [q (6), qd (6), omega_k eta_k (N_MODES), etad_k (N_MODES)].
 */

#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "stage_params.h"

#define NQ 6                        /* rigid-body axes */
#define NX (2 * NQ + 2 * N_MODES)   /* continuous states */
#define NW 6                        /* applied wrench: the discretised input */
#define NE (NX + NW)                /* size of the augmented matrix for the ZOH */
#define N_CACHE 4                   /* discretisations kept (distinct step sizes) */
#define H_REL_TOL 1e-9              /* step sizes within this relative distance share a discretisation */
#define N_FLOOR_DIM (N_FLOOR > 0 ? N_FLOOR : 1)
#define STATE_MAGIC 0x48475453u     /* "STGH" */
#define STATE_VERSION 1u

#define TWO_PI 6.283185307179586476925286766559

enum { PHASE_INSTANTIATED, PHASE_INIT, PHASE_STEP, PHASE_TERMINATED, PHASE_ERROR };
enum { LOG_EVENTS = 1, LOG_WARNING = 2, LOG_ERROR = 4, LOG_ALL = 7 };

typedef struct {
    int valid;
    double h;
    double phi[NX][NX];
    double gam[NX][NW];
} Discretization;

/* Everything that determines the simulation: plain data, copied whole by get/set/serialize state. */
typedef struct {
    int phase;
    double r[N_REAL];               /* all Real variables, indexed by value reference */
    int seed;
    int flags[N_BOOLEAN];
    double start_time;
    double time;
    double t_base;                  /* time = t_base + n_base * h_base while the step size is constant, */
    double h_base;                  /* so the time grid does not depend on how the importer rounds its  */
    int64_t n_base;                 /* communication points (h_base = 0: no grid yet)                   */
    double x[NX];
    double d[NQ];                   /* generated disturbance at `time` (applied over the next step) */
    int d_valid;
    uint64_t rng[4];                /* xoshiro256** state of the sensor noise */
    double floor_a[N_FLOOR_DIM][NQ];/* amplitude * cos(phase) */
    double floor_b[N_FLOOR_DIM][NQ];/* amplitude * sin(phase) */
    double A[NX][NX];
    double B[NX][NW];
    double C[NQ][NX];
    Discretization cache[N_CACHE];
    int cache_next;
} ModelState;

typedef struct {
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    char *name;
    int logging_on;
    int categories;                 /* LOG_* mask for debug logging */
    ModelState s;
} Instance;

/* ------------------------------------------------------------------------------------------ */
/* logging                                                                                    */

static void log_msg(const Instance *c, fmi2Status status, int cat, const char *fmt, ...)
{
    char buf[512];
    va_list ap;
    const char *category;
    if (!c || !c->logger) return;
    /* errors and warnings are always reported; event messages only with debug logging on */
    if (cat == LOG_EVENTS && !(c->logging_on && (c->categories & LOG_EVENTS))) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    for (char *p = buf; *p; ++p)
        if (*p == '%') *p = ' ';   /* the importer may treat the message as a format string */
    category = cat == LOG_ERROR ? "logStatusError" : cat == LOG_WARNING ? "logStatusWarning" : "logEvents";
    c->logger(c->env, c->name, status, category, buf);
}

#define LOG_ERR(c, ...) log_msg((c), fmi2Error, LOG_ERROR, __VA_ARGS__)

/* ------------------------------------------------------------------------------------------ */
/* random numbers: splitmix64 (seeding, floor phases) and xoshiro256** (sensor noise)          */

static uint64_t splitmix64(uint64_t *state)
{
    uint64_t z = (*state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static uint64_t xoshiro(uint64_t s[4])
{
    const uint64_t result = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
}

static double unit53(uint64_t z) { return (double)(z >> 11) * 0x1.0p-53; }   /* [0, 1) */

/* Two independent standard normal samples (Box-Muller). */
static void normal_pair(uint64_t s[4], double *z0, double *z1)
{
    const double u1 = 1.0 - unit53(xoshiro(s));   /* (0, 1] */
    const double u2 = unit53(xoshiro(s));
    const double rad = sqrt(-2.0 * log(u1));
    *z0 = rad * cos(TWO_PI * u2);
    *z1 = rad * sin(TWO_PI * u2);
}

/* ------------------------------------------------------------------------------------------ */
/* dense linear algebra on row-major n x n arrays                                              */

static void mat_mul(int n, const double *a, const double *b, double *out)
{
    for (int i = 0; i < n; ++i) {
        double *o = out + (size_t)i * n;
        for (int j = 0; j < n; ++j) o[j] = 0.0;
        for (int k = 0; k < n; ++k) {
            const double aik = a[(size_t)i * n + k];
            const double *bk = b + (size_t)k * n;
            if (aik == 0.0) continue;
            for (int j = 0; j < n; ++j) o[j] += aik * bk[j];
        }
    }
}

/* Solve Q X = P in place (P overwritten by X); LU with partial pivoting. Returns 0 on success. */
static int lu_solve(int n, double *q, double *p)
{
    for (int k = 0; k < n; ++k) {
        int piv = k;
        double best = fabs(q[(size_t)k * n + k]);
        for (int i = k + 1; i < n; ++i) {
            const double v = fabs(q[(size_t)i * n + k]);
            if (v > best) { best = v; piv = i; }
        }
        if (!(best > 0.0)) return -1;
        if (piv != k) {
            for (int j = 0; j < n; ++j) {
                double t = q[(size_t)k * n + j]; q[(size_t)k * n + j] = q[(size_t)piv * n + j]; q[(size_t)piv * n + j] = t;
                t = p[(size_t)k * n + j]; p[(size_t)k * n + j] = p[(size_t)piv * n + j]; p[(size_t)piv * n + j] = t;
            }
        }
        for (int i = k + 1; i < n; ++i) {
            const double f = q[(size_t)i * n + k] / q[(size_t)k * n + k];
            if (f == 0.0) continue;
            q[(size_t)i * n + k] = 0.0;
            for (int j = k + 1; j < n; ++j) q[(size_t)i * n + j] -= f * q[(size_t)k * n + j];
            for (int j = 0; j < n; ++j) p[(size_t)i * n + j] -= f * p[(size_t)k * n + j];
        }
    }
    for (int k = n - 1; k >= 0; --k) {
        const double dkk = q[(size_t)k * n + k];
        for (int j = 0; j < n; ++j) {
            double acc = p[(size_t)k * n + j];
            for (int i = k + 1; i < n; ++i) acc -= q[(size_t)k * n + i] * p[(size_t)i * n + j];
            p[(size_t)k * n + j] = acc / dkk;
        }
    }
    return 0;
}

/*
 * Matrix exponential, Higham (2005) "The scaling and squaring method for the matrix exponential
 * revisited": diagonal Pade approximant of degree 13 on A / 2^s, then s squarings.
 * a (n x n) is overwritten; result in out. Returns 0 on success.
 */
static int expm(int n, double *a, double *out)
{
    static const double b[14] = {
        64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
        129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
        40840800.0, 960960.0, 16380.0, 182.0, 1.0};
    const double theta13 = 5.371920351148152;
    const size_t nn = (size_t)n * n;
    double norm = 0.0;
    int s = 0, rc = 0;
    double *w = (double *)malloc(6 * nn * sizeof(double));
    double *a2, *a4, *a6, *u, *v;
    if (!w) return -1;
    a2 = w; a4 = w + nn; a6 = w + 2 * nn; u = w + 3 * nn; v = w + 4 * nn;

    for (int j = 0; j < n; ++j) {
        double col = 0.0;
        for (int i = 0; i < n; ++i) col += fabs(a[(size_t)i * n + j]);
        if (col > norm) norm = col;
    }
    if (!isfinite(norm)) { free(w); return -1; }
    if (norm > theta13) {
        s = (int)ceil(log2(norm / theta13));
        const double scale = ldexp(1.0, -s);
        for (size_t i = 0; i < nn; ++i) a[i] *= scale;
    }
    mat_mul(n, a, a, a2);
    mat_mul(n, a2, a2, a4);
    mat_mul(n, a4, a2, a6);
    /* U = A [A6 (b13 A6 + b11 A4 + b9 A2) + b7 A6 + b5 A4 + b3 A2 + b1 I] */
    for (size_t i = 0; i < nn; ++i) out[i] = b[13] * a6[i] + b[11] * a4[i] + b[9] * a2[i];
    mat_mul(n, a6, out, v);
    for (size_t i = 0; i < nn; ++i) v[i] += b[7] * a6[i] + b[5] * a4[i] + b[3] * a2[i];
    for (int i = 0; i < n; ++i) v[(size_t)i * n + i] += b[1];
    mat_mul(n, a, v, u);
    /* V = A6 (b12 A6 + b10 A4 + b8 A2) + b6 A6 + b4 A4 + b2 A2 + b0 I */
    for (size_t i = 0; i < nn; ++i) out[i] = b[12] * a6[i] + b[10] * a4[i] + b[8] * a2[i];
    mat_mul(n, a6, out, v);
    for (size_t i = 0; i < nn; ++i) v[i] += b[6] * a6[i] + b[4] * a4[i] + b[2] * a2[i];
    for (int i = 0; i < n; ++i) v[(size_t)i * n + i] += b[0];
    /* (V - U) X = (V + U) */
    for (size_t i = 0; i < nn; ++i) {
        const double p = v[i] + u[i];
        const double q = v[i] - u[i];
        out[i] = p;
        a2[i] = q;
    }
    if (lu_solve(n, a2, out) != 0) { free(w); return -1; }
    for (int k = 0; k < s; ++k) {
        mat_mul(n, out, out, a4);
        memcpy(out, a4, nn * sizeof(double));
    }
    for (size_t i = 0; i < nn; ++i)
        if (!isfinite(out[i])) rc = -1;
    free(w);
    return rc;
}

/* ------------------------------------------------------------------------------------------ */
/* model assembly                                                                             */

#define R(c, vr) ((c)->s.r[(vr)])

static int check_positive(Instance *c, int vr, int n)
{
    for (int i = 0; i < n; ++i)
        if (!(R(c, vr + i) > 0.0)) {
            LOG_ERR(c, "parameter %s = %g must be > 0", stage_real_name[vr + i], R(c, vr + i));
            return -1;
        }
    return 0;
}

static int check_nonnegative(Instance *c, int vr, int n)
{
    for (int i = 0; i < n; ++i)
        if (!(R(c, vr + i) >= 0.0)) {
            LOG_ERR(c, "parameter %s = %g must be >= 0", stage_real_name[vr + i], R(c, vr + i));
            return -1;
        }
    return 0;
}

static int validate_parameters(Instance *c)
{
    for (int vr = 0; vr < N_REAL; ++vr)
        if (stage_real_kind[vr] != KIND_OUTPUT && !isfinite(R(c, vr))) {
            LOG_ERR(c, "parameter %s = %g must be finite", stage_real_name[vr], R(c, vr));
            return -1;
        }
    if (check_positive(c, VR_MASS, 1) || check_positive(c, VR_INERTIA, 3)) return -1;
    if (check_positive(c, VR_MODE_FREQ, N_MODES)) return -1;
    for (int k = 0; k < N_MODES; ++k) {
        const double z = R(c, VR_MODE_DAMPING + k);
        if (!(z > 0.0 && z < 1.0)) {
            LOG_ERR(c, "parameter %s = %g must be in (0, 1)", stage_real_name[VR_MODE_DAMPING + k], z);
            return -1;
        }
    }
    if (check_nonnegative(c, VR_FLOOR_FREQ, N_FLOOR) || check_nonnegative(c, VR_NOISE_STD, NQ)) return -1;
    if (check_positive(c, VR_RIPPLE_PERIOD, 1) || check_positive(c, VR_CABLE_PERIOD, 1)) return -1;
    if (!(R(c, VR_STROKE_X + 1) > R(c, VR_STROKE_X))) {
        LOG_ERR(c, "parameters stroke_x[1] = %g, stroke_x[2] = %g: need stroke_x[2] > stroke_x[1]",
                R(c, VR_STROKE_X), R(c, VR_STROKE_X + 1));
        return -1;
    }
    if (!(R(c, VR_STROKE_Y + 1) > R(c, VR_STROKE_Y))) {
        LOG_ERR(c, "parameters stroke_y[1] = %g, stroke_y[2] = %g: need stroke_y[2] > stroke_y[1]",
                R(c, VR_STROKE_Y), R(c, VR_STROKE_Y + 1));
        return -1;
    }
    return 0;
}

/* Mass matrix at the POC in axis order; see services/stage/model.py:mass_matrix. */
static void mass_matrix(const Instance *c, double M[NQ][NQ])
{
    static const int axis_to_body[NQ] = {0, 1, 5, 2, 3, 4};
    const double m = R(c, VR_MASS);
    const double *r = &R(c, VR_COG_OFFSET);
    const double rx[3][3] = {{0.0, -r[2], r[1]}, {r[2], 0.0, -r[0]}, {-r[1], r[0], 0.0}};
    const double rr = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    double mb[NQ][NQ];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            mb[i][j] = i == j ? m : 0.0;
            mb[i][3 + j] = -m * rx[i][j];
            mb[3 + i][j] = m * rx[i][j];
            mb[3 + i][3 + j] = (i == j ? R(c, VR_INERTIA + i) : 0.0) + m * ((i == j ? rr : 0.0) - r[i] * r[j]);
        }
    for (int i = 0; i < NQ; ++i)
        for (int j = 0; j < NQ; ++j) M[i][j] = mb[axis_to_body[i]][axis_to_body[j]];
}

/* Inverse of a symmetric positive definite 6x6 matrix via Cholesky. Returns 0 on success. */
static int spd_inverse(double M[NQ][NQ], double inv[NQ][NQ])
{
    double L[NQ][NQ] = {{0.0}};
    for (int j = 0; j < NQ; ++j) {
        double d = M[j][j];
        for (int k = 0; k < j; ++k) d -= L[j][k] * L[j][k];
        if (!(d > 0.0)) return -1;
        L[j][j] = sqrt(d);
        for (int i = j + 1; i < NQ; ++i) {
            double v = M[i][j];
            for (int k = 0; k < j; ++k) v -= L[i][k] * L[j][k];
            L[i][j] = v / L[j][j];
        }
    }
    for (int col = 0; col < NQ; ++col) {
        double z[NQ];
        for (int i = 0; i < NQ; ++i) {   /* L z = e_col */
            double v = i == col ? 1.0 : 0.0;
            for (int k = 0; k < i; ++k) v -= L[i][k] * z[k];
            z[i] = v / L[i][i];
        }
        for (int i = NQ - 1; i >= 0; --i) {   /* L^T x = z */
            double v = z[i];
            for (int k = i + 1; k < NQ; ++k) v -= L[k][i] * inv[k][col];
            inv[i][col] = v / L[i][i];
        }
    }
    return 0;
}

static int build_model(Instance *c)
{
    ModelState *s = &c->s;
    double M[NQ][NQ], minv[NQ][NQ];
    mass_matrix(c, M);
    if (spd_inverse(M, minv) != 0) {
        LOG_ERR(c, "parameters mass, inertia, cog_offset give a mass matrix that is not positive definite");
        return -1;
    }
    memset(s->A, 0, sizeof s->A);
    memset(s->B, 0, sizeof s->B);
    memset(s->C, 0, sizeof s->C);
    for (int i = 0; i < NQ; ++i) {
        s->A[i][NQ + i] = 1.0;
        for (int j = 0; j < NW; ++j) s->B[NQ + i][j] = minv[i][j];
        for (int j = 0; j < NQ; ++j) s->C[i][j] = R(c, VR_SENSOR + NQ * i + j);
    }
    for (int k = 0; k < N_MODES; ++k) {
        const double om = TWO_PI * R(c, VR_MODE_FREQ + k);
        const double zeta = R(c, VR_MODE_DAMPING + k);
        const int ip = 2 * NQ + k, iv = 2 * NQ + N_MODES + k;
        s->A[ip][iv] = om;
        s->A[iv][ip] = -om;
        s->A[iv][iv] = -2.0 * zeta * om;
        for (int j = 0; j < NW; ++j) s->B[iv][j] = R(c, VR_MODE_INPUT + NQ * k + j);
        for (int i = 0; i < NQ; ++i) {
            double v = 0.0;
            for (int j = 0; j < NQ; ++j) v += R(c, VR_SENSOR + NQ * i + j) * R(c, VR_MODE_OUTPUT + NQ * k + j);
            s->C[i][ip] = v / om;
        }
    }
    for (int i = 0; i < N_CACHE; ++i) s->cache[i].valid = 0;
    s->cache_next = 0;
    return 0;
}

/* Zero-order-hold discretisation for step h: cached, recomputed only for a new step size. */
static const Discretization *discretization(Instance *c, double h)
{
    ModelState *s = &c->s;
    Discretization *e;
    double *aug, *ex, colscale[NW];
    for (int i = 0; i < N_CACHE; ++i)
        if (s->cache[i].valid && fabs(h - s->cache[i].h) <= H_REL_TOL * h) return &s->cache[i];

    aug = (double *)calloc(2 * (size_t)NE * NE, sizeof(double));
    if (!aug) { LOG_ERR(c, "out of memory"); return NULL; }
    ex = aug + (size_t)NE * NE;
    /* [A h, B h D; 0 0] with D a power-of-two column scaling (exact) balancing the input block */
    for (int j = 0; j < NW; ++j) {
        double mx = 0.0;
        for (int i = 0; i < NX; ++i) mx = fmax(mx, fabs(s->B[i][j] * h));
        colscale[j] = mx > 0.0 ? ldexp(1.0, -ilogb(mx)) : 1.0;
    }
    for (int i = 0; i < NX; ++i) {
        for (int j = 0; j < NX; ++j) aug[(size_t)i * NE + j] = s->A[i][j] * h;
        for (int j = 0; j < NW; ++j) aug[(size_t)i * NE + NX + j] = s->B[i][j] * h * colscale[j];
    }
    if (expm(NE, aug, ex) != 0) {
        free(aug);
        LOG_ERR(c, "matrix exponential failed for step size %g", h);
        return NULL;
    }
    e = &s->cache[s->cache_next];
    s->cache_next = (s->cache_next + 1) % N_CACHE;
    e->valid = 1;
    e->h = h;
    for (int i = 0; i < NX; ++i) {
        for (int j = 0; j < NX; ++j) e->phi[i][j] = ex[(size_t)i * NE + j];
        for (int j = 0; j < NW; ++j) e->gam[i][j] = ex[(size_t)i * NE + NX + j] / colscale[j];
    }
    free(aug);
    log_msg(c, fmi2OK, LOG_EVENTS, "discretised the plant for step size %.17g", h);
    return e;
}

/* ------------------------------------------------------------------------------------------ */
/* disturbances and outputs                                                                    */

static void init_floor(Instance *c)
{
    uint64_t sm = (uint64_t)(uint32_t)c->s.seed ^ 0xD1B54A32D192ED03ull;
    for (int k = 0; k < N_FLOOR; ++k)
        for (int j = 0; j < NQ; ++j) {
            const double ph = TWO_PI * unit53(splitmix64(&sm));
            const double amp = R(c, VR_FLOOR_AMPLITUDE + NQ * k + j);
            c->s.floor_a[k][j] = amp * cos(ph);
            c->s.floor_b[k][j] = amp * sin(ph);
        }
}

static void init_rng(Instance *c)
{
    uint64_t sm = (uint64_t)(uint32_t)c->s.seed ^ 0x6A09E667F3BCC909ull;
    for (int i = 0; i < 4; ++i) c->s.rng[i] = splitmix64(&sm);
}

/* Generated disturbance wrench d at the current time and position. */
static void compute_disturbance(Instance *c)
{
    ModelState *s = &c->s;
    const double scale = R(c, VR_DIST_SCALE);
    const double x = s->x[0], y = s->x[1];
    const double x0 = R(c, VR_STROKE_X), x1 = R(c, VR_STROKE_X + 1);
    const double y0 = R(c, VR_STROKE_Y), y1 = R(c, VR_STROKE_Y + 1);
    const double xi = (2.0 * x - (x0 + x1)) / (x1 - x0);
    const double eta = (2.0 * y - (y0 + y1)) / (y1 - y0);
    double d[NQ] = {0.0};

    if (s->flags[B_FLOOR_ON]) {
        for (int k = 0; k < N_FLOOR; ++k) {
            const double wt = TWO_PI * R(c, VR_FLOOR_FREQ + k) * s->time;
            const double sn = sin(wt), cs = cos(wt);
            for (int j = 0; j < NQ; ++j) d[j] += sn * s->floor_a[k][j] + cs * s->floor_b[k][j];
        }
    }
    if (s->flags[B_RIPPLE_ON]) {
        const double *p = &R(c, VR_RIPPLE_PROFILE);
        const double amp = 1.0 + p[0] * xi + p[1] * xi * xi + p[2] * eta + p[3] * xi * eta;
        const double th = TWO_PI * x / R(c, VR_RIPPLE_PERIOD);
        const double sn = sin(th), cs = cos(th);
        const double s2 = 2.0 * sn * cs, c2 = cs * cs - sn * sn;
        for (int j = 0; j < NQ; ++j)
            d[j] += amp * (sn * R(c, VR_RIPPLE_SIN1 + j) + cs * R(c, VR_RIPPLE_COS1 + j)
                           + s2 * R(c, VR_RIPPLE_SIN2 + j) + c2 * R(c, VR_RIPPLE_COS2 + j));
    }
    if (s->flags[B_CABLE_ON]) {
        const double per = sin(TWO_PI * x / R(c, VR_CABLE_PERIOD));
        for (int j = 0; j < NQ; ++j)
            d[j] += R(c, VR_CABLE_OFFSET + j) + R(c, VR_CABLE_LINEAR_X + j) * xi
                    + R(c, VR_CABLE_QUADRATIC_X + j) * xi * xi + R(c, VR_CABLE_LINEAR_Y + j) * eta
                    + (R(c, VR_CABLE_PERIODIC + j) + R(c, VR_CABLE_PERIODIC_X + j) * xi) * per;
    }
    for (int j = 0; j < NQ; ++j) {
        s->d[j] = scale * d[j];
        R(c, VR_D + j) = s->d[j];
    }
    s->d_valid = 1;
}

/* Outputs y (measured, with noise if drawn), pos (true POC pose) from the current state. */
static void compute_outputs(Instance *c, int draw_noise)
{
    ModelState *s = &c->s;
    double noise[NQ] = {0.0};
    if (draw_noise && s->flags[B_NOISE_ON]) {
        for (int j = 0; j < NQ; j += 2) normal_pair(s->rng, &noise[j], &noise[j + 1]);
        for (int j = 0; j < NQ; ++j) noise[j] *= R(c, VR_NOISE_STD + j);
    }
    for (int i = 0; i < NQ; ++i) {
        double v = noise[i];
        for (int j = 0; j < NX; ++j) v += s->C[i][j] * s->x[j];
        R(c, VR_Y + i) = v;
        R(c, VR_POS + i) = s->x[i];
    }
}

/* Validate, assemble, set the initial state and the outputs at the start time. */
static int prepare(Instance *c, int draw_noise)
{
    ModelState *s = &c->s;
    if (validate_parameters(c) != 0 || build_model(c) != 0) return -1;
    memset(s->x, 0, sizeof s->x);
    for (int i = 0; i < NQ; ++i) {
        s->x[i] = R(c, VR_POS0 + i);
        s->x[NQ + i] = R(c, VR_VEL0 + i);
    }
    s->time = s->start_time;
    s->h_base = 0.0;
    init_floor(c);
    init_rng(c);
    compute_disturbance(c);
    compute_outputs(c, draw_noise);
    return 0;
}

/* ------------------------------------------------------------------------------------------ */
/* FMI 2.0 API                                                                                 */

static void reset_defaults(Instance *c)
{
    ModelState *s = &c->s;
    memset(s, 0, sizeof *s);
    memcpy(s->r, stage_real_default, sizeof s->r);
    s->seed = STAGE_DEFAULT_SEED;
    for (int i = 0; i < N_BOOLEAN; ++i) s->flags[i] = stage_boolean_default[i];
    s->phase = PHASE_INSTANTIATED;
}

static int not_instance(fmi2Component c) { return c == NULL; }

#define CHECK_INSTANCE(c)                                                                    \
    do {                                                                                     \
        if (not_instance(c)) return fmi2Error;                                               \
    } while (0)

FMI2_Export const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
FMI2_Export const char *fmi2GetVersion(void) { return fmi2Version; }

FMI2_Export fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories,
                                           const fmi2String categories[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    c->logging_on = loggingOn ? 1 : 0;
    if (nCategories == 0) {
        c->categories = LOG_ALL;
        return fmi2OK;
    }
    c->categories = 0;
    for (size_t i = 0; i < nCategories; ++i) {
        const char *cat = categories ? categories[i] : NULL;
        if (!cat) continue;
        if (strcmp(cat, "logEvents") == 0) c->categories |= LOG_EVENTS;
        else if (strcmp(cat, "logStatusWarning") == 0) c->categories |= LOG_WARNING;
        else if (strcmp(cat, "logStatusError") == 0) c->categories |= LOG_ERROR;
        else {
            LOG_ERR(c, "unknown log category '%s'", cat);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                          fmi2String fmuResourceLocation,
                                          const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                          fmi2Boolean loggingOn)
{
    Instance tmp;
    Instance *c;
    (void)fmuResourceLocation;
    (void)visible;
    memset(&tmp, 0, sizeof tmp);
    tmp.logger = functions ? functions->logger : NULL;
    tmp.env = functions ? functions->componentEnvironment : NULL;
    tmp.name = (char *)(instanceName ? instanceName : "stage");
    if (fmuType != fmi2CoSimulation) {
        LOG_ERR(&tmp, "this FMU supports co-simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, STAGE_GUID) != 0) {
        LOG_ERR(&tmp, "GUID mismatch: expected %s", STAGE_GUID);
        return NULL;
    }
    c = (Instance *)calloc(1, sizeof *c);
    if (!c) {
        LOG_ERR(&tmp, "out of memory");
        return NULL;
    }
    c->logger = tmp.logger;
    c->env = tmp.env;
    c->name = (char *)malloc(strlen(tmp.name) + 1);
    if (!c->name) {
        free(c);
        return NULL;
    }
    strcpy(c->name, tmp.name);
    c->logging_on = loggingOn ? 1 : 0;
    c->categories = LOG_ALL;
    reset_defaults(c);
    log_msg(c, fmi2OK, LOG_EVENTS, "instantiated (%d states, %d modes)", NX, N_MODES);
    return (fmi2Component)c;
}

FMI2_Export void fmi2FreeInstance(fmi2Component comp)
{
    Instance *c = (Instance *)comp;
    if (!c) return;
    free(c->name);
    free(c);
}

FMI2_Export fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                           fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *c = (Instance *)comp;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    CHECK_INSTANCE(c);
    if (c->s.phase != PHASE_INSTANTIATED) {
        LOG_ERR(c, "fmi2SetupExperiment is only allowed after fmi2Instantiate");
        return fmi2Error;
    }
    if (!isfinite(startTime)) {
        LOG_ERR(c, "startTime must be finite");
        return fmi2Error;
    }
    c->s.start_time = startTime;
    c->s.time = startTime;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2EnterInitializationMode(fmi2Component comp)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (c->s.phase != PHASE_INSTANTIATED) {
        LOG_ERR(c, "fmi2EnterInitializationMode is only allowed after fmi2Instantiate/fmi2SetupExperiment");
        return fmi2Error;
    }
    c->s.phase = PHASE_INIT;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (c->s.phase != PHASE_INIT) {
        LOG_ERR(c, "fmi2ExitInitializationMode is only allowed in initialization mode");
        return fmi2Error;
    }
    if (prepare(c, 1) != 0) {
        c->s.phase = PHASE_ERROR;
        return fmi2Error;
    }
    c->s.phase = PHASE_STEP;
    log_msg(c, fmi2OK, LOG_EVENTS, "initialized at t = %g, seed %d", c->s.time, c->s.seed);
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2Terminate(fmi2Component comp)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (c->s.phase != PHASE_STEP && c->s.phase != PHASE_ERROR) {
        LOG_ERR(c, "fmi2Terminate is only allowed after initialization");
        return fmi2Error;
    }
    c->s.phase = PHASE_TERMINATED;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2Reset(fmi2Component comp)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    reset_defaults(c);
    return fmi2OK;
}

/* --- get / set ---------------------------------------------------------------------------- */

FMI2_Export fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return fmi2Error;
    if (c->s.phase == PHASE_INIT) {
        /* initial outputs (without noise) on request during initialization mode */
        for (size_t i = 0; i < nvr; ++i)
            if (vr[i] < N_REAL && stage_real_kind[vr[i]] == KIND_OUTPUT) {
                if (prepare(c, 0) != 0) return fmi2Error;
                break;
            }
    }
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] >= N_REAL) {
            LOG_ERR(c, "fmi2GetReal: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        value[i] = c->s.r[vr[i]];
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                      fmi2Integer value[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] != VR_SEED) {
            LOG_ERR(c, "fmi2GetInteger: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        value[i] = c->s.seed;
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                      fmi2Boolean value[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] < VR_BOOLEAN_BASE || vr[i] >= VR_BOOLEAN_BASE + N_BOOLEAN) {
            LOG_ERR(c, "fmi2GetBoolean: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        value[i] = c->s.flags[vr[i] - VR_BOOLEAN_BASE] ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                     fmi2String value[])
{
    Instance *c = (Instance *)comp;
    (void)vr;
    (void)value;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    LOG_ERR(c, "fmi2GetString: this FMU has no String variables");
    return fmi2Error;
}

static int settable(Instance *c, int kind, const char *name)
{
    const int ph = c->s.phase;
    if (ph == PHASE_TERMINATED || ph == PHASE_ERROR) {
        LOG_ERR(c, "cannot set %s after termination or an error", name);
        return 0;
    }
    if (kind == KIND_OUTPUT) {
        LOG_ERR(c, "cannot set output %s", name);
        return 0;
    }
    if (kind == KIND_FIXED && ph != PHASE_INSTANTIATED && ph != PHASE_INIT) {
        LOG_ERR(c, "cannot set fixed parameter %s after initialization", name);
        return 0;
    }
    return 1;
}

FMI2_Export fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                   const fmi2Real value[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        const fmi2ValueReference v = vr[i];
        if (v >= N_REAL) {
            LOG_ERR(c, "fmi2SetReal: unknown value reference %u", (unsigned)v);
            return fmi2Error;
        }
        if (!settable(c, stage_real_kind[v], stage_real_name[v])) return fmi2Error;
        /* fixed parameters are validated together at fmi2ExitInitializationMode */
        if (stage_real_kind[v] != KIND_FIXED && !isfinite(value[i])) {
            LOG_ERR(c, "%s = %g must be finite", stage_real_name[v], value[i]);
            return fmi2Error;
        }
        c->s.r[v] = value[i];
        if (stage_real_kind[v] == KIND_TUNABLE) c->s.d_valid = 0;
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                      const fmi2Integer value[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] != VR_SEED) {
            LOG_ERR(c, "fmi2SetInteger: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (!settable(c, KIND_FIXED, "seed")) return fmi2Error;
        c->s.seed = value[i];
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                      const fmi2Boolean value[])
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] < VR_BOOLEAN_BASE || vr[i] >= VR_BOOLEAN_BASE + N_BOOLEAN) {
            LOG_ERR(c, "fmi2SetBoolean: unknown value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (!settable(c, KIND_TUNABLE, stage_boolean_name[vr[i] - VR_BOOLEAN_BASE])) return fmi2Error;
        c->s.flags[vr[i] - VR_BOOLEAN_BASE] = value[i] ? 1 : 0;
        c->s.d_valid = 0;
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                     const fmi2String value[])
{
    Instance *c = (Instance *)comp;
    (void)vr;
    (void)value;
    CHECK_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    LOG_ERR(c, "fmi2SetString: this FMU has no String variables");
    return fmi2Error;
}

/* --- FMU state ---------------------------------------------------------------------------- */

typedef struct {
    uint32_t magic;
    uint32_t version;
    uint64_t size;
    char guid[64];
} StateHeader;

FMI2_Export fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate)
{
    Instance *c = (Instance *)comp;
    ModelState *copy;
    CHECK_INSTANCE(c);
    if (!FMUstate) return fmi2Error;
    copy = (ModelState *)*FMUstate;
    if (!copy) {
        copy = (ModelState *)malloc(sizeof *copy);
        if (!copy) {
            LOG_ERR(c, "out of memory");
            return fmi2Error;
        }
    }
    memcpy(copy, &c->s, sizeof *copy);
    *FMUstate = (fmi2FMUstate)copy;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate FMUstate)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (!FMUstate) return fmi2Error;
    memcpy(&c->s, FMUstate, sizeof c->s);
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (!FMUstate) return fmi2Error;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate FMUstate, size_t *size)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (!FMUstate || !size) return fmi2Error;
    *size = sizeof(StateHeader) + sizeof(ModelState);
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                             size_t size)
{
    Instance *c = (Instance *)comp;
    StateHeader hdr;
    CHECK_INSTANCE(c);
    if (!FMUstate || !serializedState || size < sizeof hdr + sizeof(ModelState)) {
        LOG_ERR(c, "fmi2SerializeFMUstate: buffer too small");
        return fmi2Error;
    }
    memset(&hdr, 0, sizeof hdr);
    hdr.magic = STATE_MAGIC;
    hdr.version = STATE_VERSION;
    hdr.size = sizeof(ModelState);
    strncpy(hdr.guid, STAGE_GUID, sizeof hdr.guid - 1);
    memcpy(serializedState, &hdr, sizeof hdr);
    memcpy(serializedState + sizeof hdr, FMUstate, sizeof(ModelState));
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte serializedState[], size_t size,
                                               fmi2FMUstate *FMUstate)
{
    Instance *c = (Instance *)comp;
    StateHeader hdr;
    ModelState *copy;
    CHECK_INSTANCE(c);
    if (!serializedState || !FMUstate || size != sizeof hdr + sizeof(ModelState)) {
        LOG_ERR(c, "fmi2DeSerializeFMUstate: wrong size of the serialized state");
        return fmi2Error;
    }
    memcpy(&hdr, serializedState, sizeof hdr);
    if (hdr.magic != STATE_MAGIC || hdr.version != STATE_VERSION || hdr.size != sizeof(ModelState)
        || strncmp(hdr.guid, STAGE_GUID, sizeof hdr.guid) != 0) {
        LOG_ERR(c, "fmi2DeSerializeFMUstate: the serialized state is not from this FMU");
        return fmi2Error;
    }
    copy = (ModelState *)*FMUstate;
    if (!copy) {
        copy = (ModelState *)malloc(sizeof *copy);
        if (!copy) return fmi2Error;
    }
    memcpy(copy, serializedState + sizeof hdr, sizeof *copy);
    *FMUstate = (fmi2FMUstate)copy;
    return fmi2OK;
}

/* --- co-simulation ------------------------------------------------------------------------ */

/* After a step: every state and output must be finite (an overflowing input, e.g. F = 1e308,
   would otherwise be reported only by the next step). Logs the first offending value. */
static int check_finite_step(Instance *c, double t0, double h)
{
    const ModelState *s = &c->s;
    for (int i = 0; i < NX; ++i)
        if (!isfinite(s->x[i])) {
            LOG_ERR(c, "fmi2DoStep from t = %.17g (h = %g): state x[%d] = %g is not finite "
                       "(inputs F/Fd too large?)", t0, h, i + 1, s->x[i]);
            return -1;
        }
    for (int i = 0; i < NQ; ++i) {
        const double v[3] = {R(c, VR_Y + i), R(c, VR_POS + i), R(c, VR_D + i)};
        const char *name[3] = {"y", "pos", "d"};
        for (int k = 0; k < 3; ++k)
            if (!isfinite(v[k])) {
                LOG_ERR(c, "fmi2DoStep from t = %.17g (h = %g): output %s[%d] = %g is not finite",
                        t0, h, name[k], i + 1, v[k]);
                return -1;
            }
    }
    return 0;
}

FMI2_Export fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint,
                                  fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *c = (Instance *)comp;
    ModelState *s;
    const Discretization *e;
    const double h = communicationStepSize;
    double w[NW], xn[NX];
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK_INSTANCE(c);
    s = &c->s;
    if (s->phase != PHASE_STEP) {
        LOG_ERR(c, "fmi2DoStep is only allowed after initialization");
        return fmi2Error;
    }
    if (!(h > 0.0) || !isfinite(h) || !isfinite(currentCommunicationPoint)) {
        LOG_ERR(c, "fmi2DoStep: communicationStepSize = %g must be > 0 and finite", h);
        return fmi2Error;
    }
    if (fabs(currentCommunicationPoint - s->time) > H_REL_TOL * h) {
        /* the importer's time is the reference: re-synchronise (e.g. after rolling back) */
        log_msg(c, fmi2OK, LOG_EVENTS, "time re-synchronised from %.17g to %.17g", s->time,
                currentCommunicationPoint);
        s->time = currentCommunicationPoint;
        s->h_base = 0.0;
        s->d_valid = 0;
    }
    if (!s->d_valid) compute_disturbance(c);
    e = discretization(c, h);
    if (!e) {
        s->phase = PHASE_ERROR;
        return fmi2Error;
    }
    for (int i = 0; i < NW; ++i) {
        double v = R(c, VR_FD + i) + s->d[i];
        for (int j = 0; j < NQ; ++j) v += R(c, VR_ALLOCATION + NQ * i + j) * R(c, VR_F + j);
        w[i] = v;
    }
    for (int i = 0; i < NX; ++i) {
        double v = 0.0;
        for (int j = 0; j < NX; ++j) v += e->phi[i][j] * s->x[j];
        for (int j = 0; j < NW; ++j) v += e->gam[i][j] * w[j];
        xn[i] = v;
    }
    memcpy(s->x, xn, sizeof xn);
    if (s->h_base == 0.0 || fabs(h - s->h_base) > H_REL_TOL * h) {
        s->t_base = s->time;
        s->h_base = h;
        s->n_base = 0;
    }
    s->n_base += 1;
    s->time = s->t_base + (double)s->n_base * s->h_base;
    compute_disturbance(c);
    compute_outputs(c, 1);
    if (check_finite_step(c, currentCommunicationPoint, h) != 0) {
        s->phase = PHASE_ERROR;
        return fmi2Error;
    }
    return fmi2OK;
}

FMI2_Export fmi2Status fmi2CancelStep(fmi2Component comp)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2CancelStep: fmi2DoStep is synchronous (canRunAsynchronuously = false)");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                                   const fmi2Integer order[], const fmi2Real value[])
{
    Instance *c = (Instance *)comp;
    (void)vr; (void)nvr; (void)order; (void)value;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs = false)");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                                    const fmi2Integer order[], fmi2Real value[])
{
    Instance *c = (Instance *)comp;
    (void)vr; (void)nvr; (void)order; (void)value;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder = 0)");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value)
{
    Instance *c = (Instance *)comp;
    (void)s; (void)value;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2GetStatus: no asynchronous step is ever pending");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (s == fmi2LastSuccessfulTime && value) {
        *value = c->s.time;
        return fmi2OK;
    }
    LOG_ERR(c, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is supported");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value)
{
    Instance *c = (Instance *)comp;
    (void)s; (void)value;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2GetIntegerStatus: not supported");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value)
{
    Instance *c = (Instance *)comp;
    CHECK_INSTANCE(c);
    if (s == fmi2Terminated && value) {
        *value = fmi2False;   /* the plant never asks to stop */
        return fmi2OK;
    }
    LOG_ERR(c, "fmi2GetBooleanStatus: only fmi2Terminated is supported");
    return fmi2Error;
}

FMI2_Export fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value)
{
    Instance *c = (Instance *)comp;
    (void)s; (void)value;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2GetStringStatus: not supported");
    return fmi2Error;
}

/* --- unsupported: directional derivatives and every model-exchange function ---------------- */

FMI2_Export fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference vUnknown_ref[],
                                                    size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                                    size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    Instance *c = (Instance *)comp;
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    CHECK_INSTANCE(c);
    LOG_ERR(c, "fmi2GetDirectionalDerivative: not supported");
    return fmi2Error;
}

#define ME_ONLY(c, fname)                                                                    \
    do {                                                                                     \
        CHECK_INSTANCE(c);                                                                   \
        LOG_ERR((Instance *)(c), fname ": model exchange is not supported (co-simulation only)"); \
        return fmi2Error;                                                                    \
    } while (0)

FMI2_Export fmi2Status fmi2EnterEventMode(fmi2Component comp) { ME_ONLY(comp, "fmi2EnterEventMode"); }

FMI2_Export fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *eventInfo)
{
    (void)eventInfo;
    ME_ONLY(comp, "fmi2NewDiscreteStates");
}

FMI2_Export fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp)
{
    ME_ONLY(comp, "fmi2EnterContinuousTimeMode");
}

FMI2_Export fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                                   fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation)
{
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    ME_ONLY(comp, "fmi2CompletedIntegratorStep");
}

FMI2_Export fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time)
{
    (void)time;
    ME_ONLY(comp, "fmi2SetTime");
}

FMI2_Export fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx)
{
    (void)x; (void)nx;
    ME_ONLY(comp, "fmi2SetContinuousStates");
}

FMI2_Export fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real derivatives[], size_t nx)
{
    (void)derivatives; (void)nx;
    ME_ONLY(comp, "fmi2GetDerivatives");
}

FMI2_Export fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real eventIndicators[], size_t ni)
{
    (void)eventIndicators; (void)ni;
    ME_ONLY(comp, "fmi2GetEventIndicators");
}

FMI2_Export fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx)
{
    (void)x; (void)nx;
    ME_ONLY(comp, "fmi2GetContinuousStates");
}

FMI2_Export fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[], size_t nx)
{
    (void)x_nominal; (void)nx;
    ME_ONLY(comp, "fmi2GetNominalsOfContinuousStates");
}
