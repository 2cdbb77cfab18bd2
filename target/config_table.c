/* Mirrors twomass/defaults.toml ([plant], [rig], [actuator], [sim], [link]) and the checks of
 * twomass/config/schema.py for those keys. Keep in step: tests/test_c_target.py compares the
 * target's --print-config with twomass.config.load_config(). */
#include "config_table.h"

#include <math.h>

#define P(f) (offsetof(target_config_t, plant) + offsetof(plant_params_t, f))
#define RIG(f) (offsetof(target_config_t, rig) + offsetof(rig_params_t, f))
#define ACT(f) (offsetof(target_config_t, actuator) + offsetof(actuator_params_t, f))
#define SIM(f) (offsetof(target_config_t, sim) + offsetof(sim_params_t, f))
#define LINK(f) (offsetof(target_config_t, link) + offsetof(link_params_t, f))

const config_key_t CONFIG_KEYS[] = {
    /* [plant]  Table 1: nominal model parameters */
    {"plant", "k", 1, {200.0}, P(k), CHECK_POSITIVE, "N/m", 0},
    {"plant", "m", 1, {0.6}, P(m), CHECK_POSITIVE, "kg", 0},
    {"plant", "M", 1, {0.75}, P(M), CHECK_POSITIVE, "kg", 0},
    {"plant", "eta", 1, {200.0}, P(eta), CHECK_NONNEG, "kg/s", 0},
    {"plant", "zeta", 1, {0.02}, P(zeta), CHECK_POSITIVE, "kg/s", 0},
    {"plant", "Psi", 1, {17.16}, P(Psi), CHECK_POSITIVE, "V s/m", 0},
    {"plant", "R", 1, {5.23}, P(R), CHECK_POSITIVE, "V/A", 0},
    {"plant", "g", 1, {9.81}, P(g), CHECK_POSITIVE, "m/s^2", 0},
    /* [rig]  the lab setup */
    {"rig", "Ts_s", 1, {2e-4}, RIG(Ts_s), CHECK_TS_RANGE, "s", 0},
    {"rig", "u_min_V", 1, {0.0}, RIG(u_min_V), CHECK_ANY, "V", 0},
    {"rig", "u_max_V", 1, {10.0}, RIG(u_max_V), CHECK_ANY, "V", 0},
    {"rig", "x1_min_m", 1, {0.0}, RIG(x1_min_m), CHECK_ANY, "m", 0},
    {"rig", "x1_max_m", 1, {0.02}, RIG(x1_max_m), CHECK_ANY, "m", 0},
    {"rig", "y_min_m", 1, {-0.002}, RIG(y_min_m), CHECK_ANY, "m", 0},
    {"rig", "y_max_m", 1, {0.022}, RIG(y_max_m), CHECK_ANY, "m", 0},
    {"rig", "jitter_amplitude_V", 1, {0.4}, RIG(jitter_amplitude_V), CHECK_NONNEG, "V", 0},
    {"rig", "jitter_freq_rad_s", 1, {450.0}, RIG(jitter_freq_rad_s), CHECK_POSITIVE, "rad/s", 0},
    {"rig", "safe_output_V", 1, {0.0}, RIG(safe_output_V), CHECK_ANY, "V", 0},
    /* [actuator]  identified: the controllers' pre-compensation, and the twin's default truth */
    {"actuator", "u_ss_coeffs", U_SS_COEFFS, {4.3, -10.0, 100.0}, ACT(u_ss_coeffs), CHECK_ANY, "V, V/m, V/m^2", 0},
    {"actuator", "k_m", 1, {1.3}, ACT(k_m), CHECK_POSITIVE, "-", 0},
    /* [sim]  the nonlinear twin's truth */
    {"sim", "u_ss_coeffs", U_SS_COEFFS, {NAN, NAN, NAN}, SIM(u_ss_coeffs), CHECK_ANY, "V, V/m, V/m^2", 1},
    {"sim", "k_m", 1, {NAN}, SIM(k_m), CHECK_POSITIVE, "-", 1},
    {"sim", "sensor_noise_std_m", 1, {2e-6}, SIM(sensor_noise_std_m), CHECK_NONNEG, "m", 0},
    {"sim", "static_friction_N", 1, {0.0}, SIM(static_friction_N), CHECK_NONNEG, "N", 0},
    {"sim", "coulomb_friction_N", 1, {0.0}, SIM(coulomb_friction_N), CHECK_NONNEG, "N", 0},
    {"sim", "stick_velocity_m_s", 1, {1e-4}, SIM(stick_velocity_m_s), CHECK_POSITIVE, "m/s", 0},
    /* [link]  host <-> target; the target uses silence_timeout_s */
    {"link", "connect_timeout_s", 1, {3.0}, LINK(connect_timeout_s), CHECK_POSITIVE, "s", 0},
    {"link", "reply_timeout_s", 1, {5.0}, LINK(reply_timeout_s), CHECK_POSITIVE, "s", 0},
    {"link", "heartbeat_s", 1, {0.2}, LINK(heartbeat_s), CHECK_POSITIVE, "s", 0},
    {"link", "silence_timeout_s", 1, {1.0}, LINK(silence_timeout_s), CHECK_POSITIVE, "s", 0},
};
const size_t CONFIG_N_KEYS = sizeof CONFIG_KEYS / sizeof CONFIG_KEYS[0];

const char *const PLANT_KEYS[PLANT_PARAMS] = {"k", "m", "M", "eta", "zeta", "Psi", "R", "g"};
const size_t PLANT_OFFSETS[PLANT_PARAMS] = {
    offsetof(plant_params_t, k),    offsetof(plant_params_t, m),   offsetof(plant_params_t, M),
    offsetof(plant_params_t, eta),  offsetof(plant_params_t, zeta), offsetof(plant_params_t, Psi),
    offsetof(plant_params_t, R),    offsetof(plant_params_t, g),
};

const plant_range_t PLANT_RANGES[PLANT_PARAMS] = {
    {"k", 1e-2, 1e7},  {"m", 1e-3, 1e3},   {"M", 1e-3, 1e3},  {"eta", 0.0, 1e6},
    {"zeta", 1e-6, 1e6}, {"Psi", 1e-3, 1e4}, {"R", 1e-3, 1e4}, {"g", 0.1, 100.0},
};

const char *const CONFIG_SKIPPED_TABLES[] = {"design", "protocol", "identify"};
const size_t CONFIG_N_SKIPPED_TABLES = sizeof CONFIG_SKIPPED_TABLES / sizeof CONFIG_SKIPPED_TABLES[0];
