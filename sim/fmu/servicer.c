/*
 * servicer.c -- FMI 2.0 servicer plant (Co-Simulation and Model Exchange in one file).
 *
 * The truth model the MPC's prediction model (mpc/models/spacecraft.py) is tested against.
 * Deliberately richer than the prediction model:
 *
 *   Translation, Clohessy-Wiltshire relative motion in the target's Hill/LVLH frame
 *   (x radial, y along-track, z cross-track), mean motion n; "orbital" switches the CW terms:
 *       xdd = 3 n^2 x + 2 n yd + a_x,   ydd = -2 n xd + a_y,   zdd = -n^2 z + a_z,
 *       a = f_act / m_true.
 *   The LVLH frame plays the role of the prediction model's inertial/orbital frame.
 *
 *   Attitude, rigid body w.r.t. the same frame as the prediction model:
 *       qdot = 1/2 q (x) (0, w),   J_true wdot = tau_act - w x J_true w.
 *   The rotation of the LVLH frame (rate n about -z_LVLH) is neglected for the attitude: it
 *   is 1e-3 rad/s against manoeuvre rates of 1e-2..1e-1 rad/s.
 *
 *   Actuators, saturation per axis then a first-order lag ("lag", T_lag > 0):
 *       u_act' = (sat(u_cmd) - u_act) / T_lag;   without lag u_act = sat(u_cmd).
 *
 *   Mismatch, m_true = mass (1 + mass_mismatch), J_true = diag(J) (1 + inertia_mismatch).
 *
 * With both mismatches 0, "orbital" and "lag" off (and commands within the limits) the
 * dynamics are exactly those of the prediction model.
 *
 * States (ME order): p(3), q(4), v(3), w(3), f_lag(3), tau_lag(3). The lag states are always
 * present; without lag their derivative is 0 and the applied input is computed algebraically.
 * Co-Simulation: fixed-step RK4, fmi2DoStep(h) takes k = ceil(h / cs_step) steps of h / k,
 * the quaternion is renormalised after each fmi2DoStep.
 *
 * Value references, start values and the variable tables come from servicer_vr.h, generated
 * together with modelDescription.xml from the table in sim/fmu/variables.py.
 *
 * Errors: invalid value references, values out of range or calls in the wrong state return
 * fmi2Error with a message through the logger and leave the instance unchanged; a numerical
 * failure (non-finite state) puts the instance into the error state (fmi2Reset leaves it).
 * No global state: any number of instances per process.
 */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "servicer_vr.h"

#define MAX_CS_SUBSTEPS 1000000000.0

typedef enum {
    MODE_INSTANTIATED,
    MODE_INITIALIZATION,
    MODE_STEP_COMPLETE, /* CS */
    MODE_EVENT,         /* ME */
    MODE_CONTINUOUS,    /* ME */
    MODE_TERMINATED,
    MODE_ERROR
} Mode;

/* Everything that makes up the FMU state (copied by fmi2GetFMUstate; plain data). */
typedef struct {
    fmi2Real r[SERVICER_N_REAL]; /* indexed by value reference */
    fmi2Boolean b[SERVICER_N_BOOLEAN];
    fmi2Real time;
    int mode;
} Data;

typedef struct {
    Data d;
    fmi2Type type;
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    char *name;
    fmi2Boolean debug;
} Instance;

#define STATE_MAGIC 0x53525643u /* "SRVC" */

typedef struct {
    unsigned int magic;
    unsigned int size;
    Data d;
} SavedState;

/* Physical constants of the current parameter values. */
typedef struct {
    double m, J[3], n, T, fmax, taumax;
    int orbital, lag;
} Phys;

/* ---------------------------------------------------------------- logging --------------- */

static void log_to(fmi2CallbackLogger logger, fmi2ComponentEnvironment env, const char *name,
                   fmi2Status status, const char *category, const char *fmt, va_list args) {
    char text[1024], escaped[2048];
    size_t i, j = 0;
    if (!logger) return;
    vsnprintf(text, sizeof text, fmt, args);
    /* The logger's message is itself a printf format: escape '%'. */
    for (i = 0; text[i] && j + 2 < sizeof escaped; i++) {
        if (text[i] == '%') escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    logger(env, name ? name : "servicer", status, category, escaped);
}

static void log_raw(fmi2CallbackLogger logger, fmi2ComponentEnvironment env,
                    const char *name, const char *fmt, ...) {
    va_list args;
    va_start(args, fmt);
    log_to(logger, env, name, fmi2Error, "logStatusError", fmt, args);
    va_end(args);
}

static fmi2Status fail(Instance *c, const char *fmt, ...) {
    va_list args;
    va_start(args, fmt);
    log_to(c->logger, c->env, c->name, fmi2Error, "logStatusError", fmt, args);
    va_end(args);
    return fmi2Error;
}

static void debug(Instance *c, const char *fmt, ...) {
    va_list args;
    if (!c->debug) return;
    va_start(args, fmt);
    log_to(c->logger, c->env, c->name, fmi2OK, "logCalls", fmt, args);
    va_end(args);
}

static fmi2Status fatal_numerics(Instance *c, const char *fmt, ...) {
    va_list args;
    va_start(args, fmt);
    log_to(c->logger, c->env, c->name, fmi2Error, "logStatusError", fmt, args);
    va_end(args);
    c->d.mode = MODE_ERROR;
    return fmi2Error;
}

static const char *mode_name(int mode) {
    switch (mode) {
        case MODE_INSTANTIATED: return "instantiated";
        case MODE_INITIALIZATION: return "initialization mode";
        case MODE_STEP_COMPLETE: return "step complete";
        case MODE_EVENT: return "event mode";
        case MODE_CONTINUOUS: return "continuous-time mode";
        case MODE_TERMINATED: return "terminated";
        default: return "error state (call fmi2Reset)";
    }
}

/* ---------------------------------------------------------------- model ----------------- */

static void set_defaults(Data *d) {
    memcpy(d->r, SERVICER_REAL_START, sizeof d->r);
    memcpy(d->b, SERVICER_BOOLEAN_START, sizeof d->b);
    d->time = 0.0;
    d->mode = MODE_INSTANTIATED;
}

static void physics(const Data *d, Phys *P) {
    const double *r = d->r;
    double js = 1.0 + r[VR_INERTIA_MISMATCH];
    P->m = r[VR_MASS] * (1.0 + r[VR_MASS_MISMATCH]);
    P->J[0] = r[VR_J_XX] * js;
    P->J[1] = r[VR_J_YY] * js;
    P->J[2] = r[VR_J_ZZ] * js;
    P->n = r[VR_N];
    P->T = r[VR_T_LAG];
    P->fmax = r[VR_F_MAX];
    P->taumax = r[VR_TAU_MAX];
    P->orbital = d->b[VR_ORBITAL - SERVICER_BOOLEAN_VR0] != fmi2False;
    P->lag = d->b[VR_LAG - SERVICER_BOOLEAN_VR0] != fmi2False && P->T > 0.0;
}

static double sat(double u, double limit) {
    return u > limit ? limit : (u < -limit ? -limit : u);
}

static void gather(const Data *d, double *s, double *ucmd) {
    int i;
    for (i = 0; i < SERVICER_N_STATES; i++) s[i] = d->r[SERVICER_STATE_VR[i]];
    for (i = 0; i < SERVICER_N_INPUTS; i++) ucmd[i] = d->r[SERVICER_INPUT_VR[i]];
}

/* Saturated commands and the applied input (f_act, tau_act). */
static void actuators(const Phys *P, const double *s, const double *ucmd, double *usat,
                      double *uact) {
    int i;
    for (i = 0; i < 3; i++) {
        usat[i] = sat(ucmd[i], P->fmax);
        usat[3 + i] = sat(ucmd[3 + i], P->taumax);
        uact[i] = P->lag ? s[SX_F_LAG_X + i] : usat[i];
        uact[3 + i] = P->lag ? s[SX_TAU_LAG_X + i] : usat[3 + i];
    }
}

static void rhs(const Phys *P, const double *s, const double *ucmd, double *ds) {
    double usat[6], ua[6];
    const double *q = s + SX_Q_W, *w = s + SX_W_X, *v = s + SX_V_X, *p = s + SX_P_X;
    double Jw[3];
    int i;

    actuators(P, s, ucmd, usat, ua);

    for (i = 0; i < 3; i++) ds[SX_P_X + i] = v[i];

    ds[SX_Q_W] = -0.5 * (q[1] * w[0] + q[2] * w[1] + q[3] * w[2]);
    ds[SX_Q_X] = 0.5 * (q[0] * w[0] + (q[2] * w[2] - q[3] * w[1]));
    ds[SX_Q_Y] = 0.5 * (q[0] * w[1] + (q[3] * w[0] - q[1] * w[2]));
    ds[SX_Q_Z] = 0.5 * (q[0] * w[2] + (q[1] * w[1] - q[2] * w[0]));

    for (i = 0; i < 3; i++) ds[SX_V_X + i] = ua[i] / P->m;
    if (P->orbital) {
        double n = P->n;
        ds[SX_V_X] += 3.0 * n * n * p[0] + 2.0 * n * v[1];
        ds[SX_V_Y] += -2.0 * n * v[0];
        ds[SX_V_Z] += -n * n * p[2];
    }

    for (i = 0; i < 3; i++) Jw[i] = P->J[i] * w[i];
    ds[SX_W_X] = (ua[3] - (w[1] * Jw[2] - w[2] * Jw[1])) / P->J[0];
    ds[SX_W_Y] = (ua[4] - (w[2] * Jw[0] - w[0] * Jw[2])) / P->J[1];
    ds[SX_W_Z] = (ua[5] - (w[0] * Jw[1] - w[1] * Jw[0])) / P->J[2];

    for (i = 0; i < 3; i++) {
        ds[SX_F_LAG_X + i] = P->lag ? (usat[i] - s[SX_F_LAG_X + i]) / P->T : 0.0;
        ds[SX_TAU_LAG_X + i] = P->lag ? (usat[3 + i] - s[SX_TAU_LAG_X + i]) / P->T : 0.0;
    }
}

static void rk4(const Phys *P, double *s, const double *ucmd, double h) {
    double k1[SERVICER_N_STATES], k2[SERVICER_N_STATES], k3[SERVICER_N_STATES];
    double k4[SERVICER_N_STATES], tmp[SERVICER_N_STATES];
    int i;
    rhs(P, s, ucmd, k1);
    for (i = 0; i < SERVICER_N_STATES; i++) tmp[i] = s[i] + h / 2 * k1[i];
    rhs(P, tmp, ucmd, k2);
    for (i = 0; i < SERVICER_N_STATES; i++) tmp[i] = s[i] + h / 2 * k2[i];
    rhs(P, tmp, ucmd, k3);
    for (i = 0; i < SERVICER_N_STATES; i++) tmp[i] = s[i] + h * k3[i];
    rhs(P, tmp, ucmd, k4);
    for (i = 0; i < SERVICER_N_STATES; i++)
        s[i] = s[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
}

static double quat_norm(const double *q) {
    return sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
}

/* Initial states from the parameters p0_*, q0_* (normalised), v0_*, w0_*. */
static void initial_states(Data *d) {
    double norm;
    int i;
    for (i = 0; i < SERVICER_N_STATES; i++)
        if (SERVICER_STATE_INITIAL_VR[i] >= 0)
            d->r[SERVICER_STATE_VR[i]] = d->r[SERVICER_STATE_INITIAL_VR[i]];
    norm = quat_norm(d->r + VR_Q_W);
    if (norm > 0.0 && isfinite(norm))
        for (i = 0; i < 4; i++) d->r[VR_Q_W + i] /= norm;
}

/* Compute the algebraic variables (applied input, derivatives) into d->r. */
static void evaluate(Data *d) {
    double s[SERVICER_N_STATES], ucmd[SERVICER_N_INPUTS], ds[SERVICER_N_STATES];
    double usat[SERVICER_N_INPUTS], ua[SERVICER_N_INPUTS];
    Phys P;
    int i;
    if (d->mode == MODE_INSTANTIATED || d->mode == MODE_INITIALIZATION) initial_states(d);
    physics(d, &P);
    gather(d, s, ucmd);
    rhs(&P, s, ucmd, ds);
    actuators(&P, s, ucmd, usat, ua);
    for (i = 0; i < SERVICER_N_STATES; i++) d->r[SERVICER_DERIVATIVE_VR[i]] = ds[i];
    for (i = 0; i < SERVICER_N_INPUTS; i++) d->r[SERVICER_APPLIED_VR[i]] = ua[i];
}

static fmi2Status check_real(Instance *c, fmi2ValueReference vr, fmi2Real value) {
    const char *name = SERVICER_REAL_NAME[vr];
    int mode = c->d.mode, i;
    switch (SERVICER_REAL_SETTABLE[vr]) {
        case 0:
            for (i = 0; i < SERVICER_N_STATES; i++)
                if (SERVICER_STATE_VR[i] == vr && SERVICER_STATE_INITIAL_VR[i] >= 0)
                    return fail(c, "`%s` is calculated by the FMU and cannot be set; set its "
                                   "initial value through the parameter `%s`.",
                                name, SERVICER_REAL_NAME[SERVICER_STATE_INITIAL_VR[i]]);
            return fail(c, "`%s` is calculated by the FMU and cannot be set.", name);
        case 1:
            if (mode != MODE_INSTANTIATED && mode != MODE_INITIALIZATION)
                return fail(c,
                            "`%s` can only be set before fmi2ExitInitializationMode (call "
                            "fmi2Reset first), but the instance is in %s.",
                            name, mode_name(mode));
            break;
        default:
            if (mode == MODE_TERMINATED || mode == MODE_ERROR)
                return fail(c, "cannot set input `%s`: the instance is %s.", name,
                            mode_name(mode));
    }
    if (!isfinite(value))
        return fail(c, "`%s` must be finite, but got %g.", name, value);
    switch (SERVICER_REAL_LOWER_KIND[vr]) {
        case 1:
            if (value < SERVICER_REAL_LOWER[vr])
                return fail(c, "`%s >= %g` [%s] must hold, but got %s=%g.", name,
                            SERVICER_REAL_LOWER[vr], SERVICER_REAL_UNIT[vr], name, value);
            break;
        case 2:
            if (value <= SERVICER_REAL_LOWER[vr])
                return fail(c, "`%s > %g` [%s] must hold, but got %s=%g.", name,
                            SERVICER_REAL_LOWER[vr], SERVICER_REAL_UNIT[vr], name, value);
            break;
        default: break;
    }
    return fmi2OK;
}

static Instance *instance(fmi2Component c) { return (Instance *)c; }

#define REQUIRE_INSTANCE(c)                   \
    do {                                      \
        if ((c) == NULL) return fmi2Error;    \
    } while (0)

static fmi2Status require_mode(Instance *c, const char *fn, int allowed_mask) {
    if (!(allowed_mask & (1 << c->d.mode)))
        return fail(c, "%s is not allowed when the instance is in %s.", fn,
                    mode_name(c->d.mode));
    return fmi2OK;
}

#define M(mode) (1 << (mode))
#define ANY_MODE_BUT_ERROR                                                                  \
    (M(MODE_INSTANTIATED) | M(MODE_INITIALIZATION) | M(MODE_STEP_COMPLETE) | M(MODE_EVENT) | \
     M(MODE_CONTINUOUS) | M(MODE_TERMINATED))

static fmi2Status require_type(Instance *c, const char *fn, fmi2Type type) {
    if (c->type != type)
        return fail(c, "%s is a %s function, but the instance was created for %s.", fn,
                    type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation",
                    c->type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation");
    return fmi2OK;
}

/* ---------------------------------------------------------------- common API ------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    REQUIRE_INSTANCE(c);
    instance(c)->debug = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    fmi2CallbackLogger logger = functions ? functions->logger : NULL;
    fmi2ComponentEnvironment env = functions ? functions->componentEnvironment : NULL;
    Instance *c;
    (void)fmuResourceLocation;
    (void)visible;

    if (!instanceName || !instanceName[0]) {
        log_raw(logger, env, instanceName, "fmi2Instantiate: empty instance name.");
        return NULL;
    }
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        log_raw(logger, env, instanceName, "fmi2Instantiate: unknown fmuType %d.", (int)fmuType);
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, SERVICER_GUID) != 0) {
        log_raw(logger, env, instanceName,
                "fmi2Instantiate: GUID %s does not match the binary's %s; the "
                "modelDescription.xml belongs to another build.",
                fmuGUID ? fmuGUID : "(null)", SERVICER_GUID);
        return NULL;
    }

    c = (Instance *)calloc(1, sizeof(Instance));
    if (!c) return NULL;
    c->name = (char *)malloc(strlen(instanceName) + 1);
    if (!c->name) {
        free(c);
        return NULL;
    }
    strcpy(c->name, instanceName);
    c->type = fmuType;
    c->logger = logger;
    c->env = env;
    c->debug = loggingOn;
    set_defaults(&c->d);
    debug(c, "fmi2Instantiate(%s)", fmuType == fmi2CoSimulation ? "CS" : "ME");
    return c;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = instance(c);
    if (!inst) return;
    free(inst->name);
    free(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Instance *inst = instance(c);
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    REQUIRE_INSTANCE(c);
    if (require_mode(inst, "fmi2SetupExperiment", M(MODE_INSTANTIATED)) != fmi2OK)
        return fmi2Error;
    if (!isfinite(startTime)) return fail(inst, "startTime must be finite, but got %g.", startTime);
    inst->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Instance *inst = instance(c);
    REQUIRE_INSTANCE(c);
    if (require_mode(inst, "fmi2EnterInitializationMode", M(MODE_INSTANTIATED)) != fmi2OK)
        return fmi2Error;
    inst->d.mode = MODE_INITIALIZATION;
    initial_states(&inst->d);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = instance(c);
    Data *d;
    double norm;
    REQUIRE_INSTANCE(c);
    d = &inst->d;
    if (require_mode(inst, "fmi2ExitInitializationMode", M(MODE_INITIALIZATION)) != fmi2OK)
        return fmi2Error;
    norm = quat_norm(d->r + VR_Q0_W);
    if (!(norm > 1e-12))
        return fail(inst, "the initial quaternion (q0_w, q0_x, q0_y, q0_z) must be non-zero, "
                          "but has norm %g.", norm);
    if (inst->type == fmi2CoSimulation && d->b[VR_LAG - SERVICER_BOOLEAN_VR0] &&
        d->r[VR_T_LAG] > 0.0 && d->r[VR_CS_STEP] > d->r[VR_T_LAG])
        return fail(inst,
                    "`cs_step <= T_lag` must hold for an accurate and stable RK4 of the "
                    "actuator lag, but got cs_step=%g s, T_lag=%g s; lower cs_step or switch "
                    "the lag off.",
                    d->r[VR_CS_STEP], d->r[VR_T_LAG]);
    initial_states(d);
    d->mode = inst->type == fmi2CoSimulation ? MODE_STEP_COMPLETE : MODE_EVENT;
    evaluate(d);
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Instance *inst = instance(c);
    REQUIRE_INSTANCE(c);
    if (require_mode(inst, "fmi2Terminate",
                     M(MODE_STEP_COMPLETE) | M(MODE_EVENT) | M(MODE_CONTINUOUS)) != fmi2OK)
        return fmi2Error;
    inst->d.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = instance(c);
    REQUIRE_INSTANCE(c);
    set_defaults(&inst->d);
    debug(inst, "fmi2Reset");
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    Instance *inst = instance(c);
    size_t i;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    if (require_mode(inst, "fmi2GetReal", ANY_MODE_BUT_ERROR) != fmi2OK) return fmi2Error;
    for (i = 0; i < nvr; i++)
        if (vr[i] >= SERVICER_N_REAL)
            return fail(inst, "fmi2GetReal: invalid value reference %u (Reals are 0..%d).",
                        vr[i], SERVICER_N_REAL - 1);
    evaluate(&inst->d);
    for (i = 0; i < nvr; i++) value[i] = inst->d.r[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    (void)value;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    return fail(instance(c), "fmi2GetInteger: invalid value reference %u (the FMU has no "
                             "Integer variables).", vr[0]);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    Instance *inst = instance(c);
    size_t i;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    for (i = 0; i < nvr; i++)
        if (vr[i] < SERVICER_BOOLEAN_VR0 || vr[i] >= SERVICER_BOOLEAN_VR0 + SERVICER_N_BOOLEAN)
            return fail(inst, "fmi2GetBoolean: invalid value reference %u (Booleans are %d..%d).",
                        vr[i], SERVICER_BOOLEAN_VR0,
                        SERVICER_BOOLEAN_VR0 + SERVICER_N_BOOLEAN - 1);
    for (i = 0; i < nvr; i++) value[i] = inst->d.b[vr[i] - SERVICER_BOOLEAN_VR0];
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)value;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    return fail(instance(c), "fmi2GetString: invalid value reference %u (the FMU has no "
                             "String variables).", vr[0]);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    Instance *inst = instance(c);
    size_t i;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    /* Validate everything first: a refused call changes nothing. */
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= SERVICER_N_REAL)
            return fail(inst, "fmi2SetReal: invalid value reference %u (Reals are 0..%d).",
                        vr[i], SERVICER_N_REAL - 1);
        if (check_real(inst, vr[i], value[i]) != fmi2OK) return fmi2Error;
    }
    for (i = 0; i < nvr; i++) inst->d.r[vr[i]] = value[i];
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    (void)value;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    return fail(instance(c), "fmi2SetInteger: invalid value reference %u (the FMU has no "
                             "Integer variables).", vr[0]);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    Instance *inst = instance(c);
    size_t i;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    for (i = 0; i < nvr; i++) {
        if (vr[i] < SERVICER_BOOLEAN_VR0 || vr[i] >= SERVICER_BOOLEAN_VR0 + SERVICER_N_BOOLEAN)
            return fail(inst, "fmi2SetBoolean: invalid value reference %u (Booleans are %d..%d).",
                        vr[i], SERVICER_BOOLEAN_VR0,
                        SERVICER_BOOLEAN_VR0 + SERVICER_N_BOOLEAN - 1);
        if (SERVICER_BOOLEAN_SETTABLE[vr[i] - SERVICER_BOOLEAN_VR0] == 1 &&
            inst->d.mode != MODE_INSTANTIATED && inst->d.mode != MODE_INITIALIZATION)
            return fail(inst,
                        "`%s` can only be set before fmi2ExitInitializationMode (call "
                        "fmi2Reset first), but the instance is in %s.",
                        SERVICER_BOOLEAN_NAME[vr[i] - SERVICER_BOOLEAN_VR0],
                        mode_name(inst->d.mode));
    }
    for (i = 0; i < nvr; i++)
        inst->d.b[vr[i] - SERVICER_BOOLEAN_VR0] = value[i] ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)value;
    REQUIRE_INSTANCE(c);
    if (nvr == 0) return fmi2OK;
    return fail(instance(c), "fmi2SetString: invalid value reference %u (the FMU has no "
                             "String variables).", vr[0]);
}

/* ---------------------------------------------------------------- FMU state ------------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *inst = instance(c);
    SavedState *s;
    REQUIRE_INSTANCE(c);
    if (!FMUstate) return fail(inst, "fmi2GetFMUstate: FMUstate is NULL.");
    s = (SavedState *)*FMUstate;
    if (!s) {
        s = (SavedState *)malloc(sizeof(SavedState));
        if (!s) return fail(inst, "fmi2GetFMUstate: out of memory.");
    } else if (s->magic != STATE_MAGIC) {
        return fail(inst, "fmi2GetFMUstate: not an FMU state of this FMU.");
    }
    s->magic = STATE_MAGIC;
    s->size = (unsigned int)sizeof(SavedState);
    s->d = inst->d;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    Instance *inst = instance(c);
    const SavedState *s = (const SavedState *)FMUstate;
    REQUIRE_INSTANCE(c);
    if (!s || s->magic != STATE_MAGIC) return fail(inst, "fmi2SetFMUstate: invalid FMU state.");
    inst->d = s->d;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    REQUIRE_INSTANCE(c);
    if (FMUstate && *FMUstate) {
        free(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    REQUIRE_INSTANCE(c);
    *size = sizeof(SavedState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    Instance *inst = instance(c);
    const SavedState *s = (const SavedState *)FMUstate;
    REQUIRE_INSTANCE(c);
    if (!s || s->magic != STATE_MAGIC)
        return fail(inst, "fmi2SerializeFMUstate: invalid FMU state.");
    if (size < sizeof(SavedState))
        return fail(inst, "fmi2SerializeFMUstate: buffer of %lu bytes, need %lu.",
                    (unsigned long)size, (unsigned long)sizeof(SavedState));
    memcpy(serializedState, s, sizeof(SavedState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    Instance *inst = instance(c);
    SavedState tmp, *s;
    REQUIRE_INSTANCE(c);
    if (size != sizeof(SavedState))
        return fail(inst, "fmi2DeSerializeFMUstate: %lu bytes, expected %lu.",
                    (unsigned long)size, (unsigned long)sizeof(SavedState));
    memcpy(&tmp, serializedState, sizeof tmp);
    if (tmp.magic != STATE_MAGIC || tmp.size != sizeof(SavedState))
        return fail(inst, "fmi2DeSerializeFMUstate: not a serialized state of this FMU.");
    s = (SavedState *)*FMUstate;
    if (!s) {
        s = (SavedState *)malloc(sizeof(SavedState));
        if (!s) return fail(inst, "fmi2DeSerializeFMUstate: out of memory.");
    }
    *s = tmp;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    REQUIRE_INSTANCE(c);
    return fail(instance(c), "fmi2GetDirectionalDerivative is not provided "
                             "(providesDirectionalDerivative=false).");
}

/* ---------------------------------------------------------------- Model Exchange -------- */

#define ME_CHECK(c, fn, mask)                                                      \
    do {                                                                           \
        REQUIRE_INSTANCE(c);                                                       \
        if (require_type(instance(c), fn, fmi2ModelExchange) != fmi2OK) return fmi2Error; \
        if (require_mode(instance(c), fn, mask) != fmi2OK) return fmi2Error;       \
    } while (0)

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    ME_CHECK(c, "fmi2EnterEventMode", M(MODE_EVENT) | M(MODE_CONTINUOUS));
    instance(c)->d.mode = MODE_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    ME_CHECK(c, "fmi2NewDiscreteStates", M(MODE_EVENT));
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    ME_CHECK(c, "fmi2EnterContinuousTimeMode", M(MODE_EVENT));
    instance(c)->d.mode = MODE_CONTINUOUS;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    ME_CHECK(c, "fmi2CompletedIntegratorStep", M(MODE_CONTINUOUS));
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    ME_CHECK(c, "fmi2SetTime", M(MODE_INSTANTIATED) | M(MODE_INITIALIZATION) | M(MODE_EVENT) |
                                   M(MODE_CONTINUOUS));
    instance(c)->d.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    Instance *inst;
    size_t i;
    ME_CHECK(c, "fmi2SetContinuousStates", M(MODE_EVENT) | M(MODE_CONTINUOUS));
    inst = instance(c);
    if (nx != SERVICER_N_STATES)
        return fail(inst, "fmi2SetContinuousStates: nx=%lu, but the FMU has %d states.",
                    (unsigned long)nx, SERVICER_N_STATES);
    for (i = 0; i < nx; i++) inst->d.r[SERVICER_STATE_VR[i]] = x[i];
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    Instance *inst;
    size_t i;
    ME_CHECK(c, "fmi2GetDerivatives", ANY_MODE_BUT_ERROR);
    inst = instance(c);
    if (nx != SERVICER_N_STATES)
        return fail(inst, "fmi2GetDerivatives: nx=%lu, but the FMU has %d states.",
                    (unsigned long)nx, SERVICER_N_STATES);
    evaluate(&inst->d);
    for (i = 0; i < nx; i++) derivatives[i] = inst->d.r[SERVICER_DERIVATIVE_VR[i]];
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    ME_CHECK(c, "fmi2GetEventIndicators", ANY_MODE_BUT_ERROR);
    if (ni != 0)
        return fail(instance(c), "fmi2GetEventIndicators: ni=%lu, but the FMU has none.",
                    (unsigned long)ni);
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    Instance *inst;
    size_t i;
    ME_CHECK(c, "fmi2GetContinuousStates", ANY_MODE_BUT_ERROR);
    inst = instance(c);
    if (nx != SERVICER_N_STATES)
        return fail(inst, "fmi2GetContinuousStates: nx=%lu, but the FMU has %d states.",
                    (unsigned long)nx, SERVICER_N_STATES);
    if (inst->d.mode == MODE_INSTANTIATED || inst->d.mode == MODE_INITIALIZATION)
        initial_states(&inst->d);
    for (i = 0; i < nx; i++) x[i] = inst->d.r[SERVICER_STATE_VR[i]];
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    size_t i;
    ME_CHECK(c, "fmi2GetNominalsOfContinuousStates", ANY_MODE_BUT_ERROR);
    if (nx != SERVICER_N_STATES)
        return fail(instance(c), "fmi2GetNominalsOfContinuousStates: nx=%lu, but the FMU has "
                                 "%d states.", (unsigned long)nx, SERVICER_N_STATES);
    for (i = 0; i < nx; i++) x_nominal[i] = 1.0;
    return fmi2OK;
}

/* ---------------------------------------------------------------- Co-Simulation --------- */

#define CS_CHECK(c, fn)                                                             \
    do {                                                                            \
        REQUIRE_INSTANCE(c);                                                        \
        if (require_type(instance(c), fn, fmi2CoSimulation) != fmi2OK) return fmi2Error; \
    } while (0)

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    (void)vr;
    (void)order;
    (void)value;
    CS_CHECK(c, "fmi2SetRealInputDerivatives");
    if (nvr == 0) return fmi2OK;
    return fail(instance(c), "fmi2SetRealInputDerivatives: inputs are held constant over a "
                             "step (canInterpolateInputs=false).");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    (void)vr;
    (void)order;
    (void)value;
    CS_CHECK(c, "fmi2GetRealOutputDerivatives");
    if (nvr == 0) return fmi2OK;
    return fail(instance(c), "fmi2GetRealOutputDerivatives: not provided "
                             "(maxOutputDerivativeOrder=0).");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentCommunicationPoint) {
    Instance *inst;
    Data *d;
    double s[SERVICER_N_STATES], ucmd[SERVICER_N_INPUTS], ratio, hs, norm;
    double h = communicationStepSize;
    long k, i;
    int j;
    Phys P;
    (void)noSetFMUStatePriorToCurrentCommunicationPoint;
    CS_CHECK(c, "fmi2DoStep");
    inst = instance(c);
    d = &inst->d;
    if (require_mode(inst, "fmi2DoStep", M(MODE_STEP_COMPLETE)) != fmi2OK) return fmi2Error;
    if (!(h > 0.0) || !isfinite(h) || !isfinite(currentCommunicationPoint))
        return fail(inst, "fmi2DoStep: the step size must be positive and finite, but got "
                          "h=%g at t=%g.", h, currentCommunicationPoint);
    ratio = h / d->r[VR_CS_STEP];
    if (ratio > MAX_CS_SUBSTEPS)
        return fail(inst, "fmi2DoStep: h=%g s needs %g internal steps of cs_step=%g s; "
                          "raise cs_step or shorten the step.", h, ratio, d->r[VR_CS_STEP]);
    /* ceil with a relative guard: h/cs_step = 100.00000000000001 must give 100 steps. */
    k = (long)ceil(ratio * (1.0 - 1e-12));
    if (k < 1) k = 1;
    hs = h / (double)k;

    physics(d, &P);
    gather(d, s, ucmd);
    for (i = 0; i < k; i++) rk4(&P, s, ucmd, hs);
    norm = quat_norm(s + SX_Q_W);
    for (j = 0; j < SERVICER_N_STATES; j++)
        if (!isfinite(s[j])) norm = NAN;
    if (!(norm > 0.0) || !isfinite(norm))
        return fatal_numerics(inst, "fmi2DoStep: the state became non-finite in the step "
                                        "from t=%g to t=%g.", currentCommunicationPoint,
                                  currentCommunicationPoint + h);
    for (j = 0; j < 4; j++) s[SX_Q_W + j] /= norm;
    for (j = 0; j < SERVICER_N_STATES; j++) d->r[SERVICER_STATE_VR[j]] = s[j];
    d->time = currentCommunicationPoint + h;
    evaluate(d);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    CS_CHECK(c, "fmi2CancelStep");
    return fail(instance(c), "fmi2CancelStep: steps are synchronous (canRunAsynchronuously="
                             "false), there is nothing to cancel.");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    CS_CHECK(c, "fmi2GetStatus");
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    CS_CHECK(c, "fmi2GetRealStatus");
    if (s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = instance(c)->d.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    CS_CHECK(c, "fmi2GetIntegerStatus");
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    CS_CHECK(c, "fmi2GetBooleanStatus");
    if (s != fmi2Terminated) return fmi2Discard;
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    CS_CHECK(c, "fmi2GetStringStatus");
    return fmi2Discard;
}
