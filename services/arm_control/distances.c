/* The safety filter's sphere distances for one arm at one q (arm-control, checks.py).
 *
 * The same arithmetic as checks.reference_measure, in one pass without temporaries: the filter
 * measures ~1,300 self pairs, ~5,000 pairs with the other arm and ~200 obstacle distances two to
 * eight times per arm per frame, and as whole-array numpy that took ~110 us a call (several times
 * that on a loaded machine), about a third of an arm's step.
 *
 * Spheres are rows of 4 doubles: x, y, z, radius [m]. Distances are between surfaces.
 */
#include <math.h>
#include <stdint.h>

static double box_sdf(const double *c, const double *box)  /* box: centre (3), half size (3) */
{
    double outside = 0.0, inside = -INFINITY;
    for (int a = 0; a < 3; ++a) {
        double d = fabs(c[a] - box[a]) - box[3 + a];
        if (d > 0.0) outside += d * d;
        if (d > inside) inside = d;
    }
    return sqrt(outside) + (inside < 0.0 ? inside : 0.0);
}

static double surface_distance(const double *a, const double *b)
{
    double dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
    return sqrt(dx * dx + dy * dy + dz * dz) - a[3] - b[3];
}

static int all_finite(const double *x, int64_t n)
{
    for (int64_t i = 0; i < n; ++i)
        if (!isfinite(x[i])) return 0;
    return 1;
}

/* out: self, other (hand pairs apart), env, hand (between the hands) minima, then the pairs
 * within activation: self and other pairs under act_m, obstacle distances under act_env_m.
 * Without another arm (other == NULL) the other and hand minima are +inf. A non-finite sphere
 * makes every output NaN, as numpy's minimum would (never "far from everything"). */
void bunny_arm_distances(const double *spheres, int64_t n_spheres, const int64_t *pairs, int64_t n_pairs,
                         const int64_t *moving, int64_t n_moving,
                         const double *boxes, int64_t n_boxes, double floor_z,
                         const double *other, int64_t n_other, const uint8_t *hand_pair,
                         double act_m, double act_env_m, double *out)
{
    if (!all_finite(spheres, 4 * n_spheres) || (other != 0 && !all_finite(other, 4 * n_other))) {
        for (int i = 0; i < 5; ++i) out[i] = NAN;
        return;
    }
    double self_m = INFINITY, other_m = INFINITY, env_m = INFINITY, hand_m = INFINITY;
    int64_t active = 0;
    for (int64_t p = 0; p < n_pairs; ++p) {
        double d = surface_distance(spheres + 4 * pairs[2 * p], spheres + 4 * pairs[2 * p + 1]);
        if (d < self_m) self_m = d;
        active += d < act_m;
    }
    for (int64_t i = 0; i < n_moving; ++i) {
        const double *a = spheres + 4 * moving[i];
        for (int64_t k = 0; k < n_boxes; ++k) {
            double d = box_sdf(a, boxes + 6 * k) - a[3];
            if (d < env_m) env_m = d;
            active += d < act_env_m;
        }
        double d = a[2] - floor_z - a[3];
        if (d < env_m) env_m = d;
        active += d < act_env_m;
        if (other == 0) continue;
        const uint8_t *hand_row = hand_pair + i * n_other;
        for (int64_t j = 0; j < n_other; ++j) {
            double d = surface_distance(a, other + 4 * j);
            if (hand_row[j]) {
                if (d < hand_m) hand_m = d;
            } else {
                if (d < other_m) other_m = d;
                active += d < act_m;
            }
        }
    }
    out[0] = self_m;
    out[1] = other_m;
    out[2] = env_m;
    out[3] = hand_m;
    out[4] = (double)active;
}
