/* The target's configuration: the tables of twomass/defaults.toml that the emulator reads for its
 * twin and its limits ([plant], [rig], [actuator], [sim], [sim.plant], [link]), with the same
 * defaults (config_table.c mirrors defaults.toml), merged from --config files, later files winning. */
#ifndef TM_CONFIG_H
#define TM_CONFIG_H

#include <stddef.h>
#include <stdio.h>

#define CONFIG_MAX_FILES 32
#define CONFIG_PATH_MAX 1024
#define CONFIG_FILE_MAX_BYTES (1u << 20) /* as twomass.config.load.TOML_MAX_BYTES */
#define U_SS_COEFFS 3

typedef struct {
    double k;    /* N/m    spring constant */
    double m;    /* kg     active mass */
    double M;    /* kg     passive mass (load) */
    double eta;  /* kg/s   viscous damping of the active mass */
    double zeta; /* kg/s   viscous damping of the connecting spring */
    double Psi;  /* V s/m  actuator EMF constant */
    double R;    /* V/A    actuator resistance */
    double g;    /* m/s^2  gravitational acceleration */
} plant_params_t;

#define PLANT_PARAMS 8

typedef struct {
    double Ts_s;
    double u_min_V;
    double u_max_V;
    double x1_min_m;
    double x1_max_m;
    double y_min_m;
    double y_max_m;
    double jitter_amplitude_V;
    double jitter_freq_rad_s;
    double safe_output_V;
} rig_params_t;

typedef struct {
    double u_ss_coeffs[U_SS_COEFFS]; /* V, V/m, V/m^2 */
    double k_m;                      /* - */
} actuator_params_t;

typedef struct {
    double u_ss_coeffs[U_SS_COEFFS];
    double k_m;
    double sensor_noise_std_m;
    double static_friction_N;
    double coulomb_friction_N;
    double stick_velocity_m_s;
} sim_params_t;

typedef struct {
    double connect_timeout_s;
    double reply_timeout_s;
    double heartbeat_s;
    double silence_timeout_s;
} link_params_t;

typedef struct {
    plant_params_t plant;
    rig_params_t rig;
    actuator_params_t actuator;
    sim_params_t sim;
    link_params_t link;
    plant_params_t sim_plant_over; /* [sim.plant]: the keys given (see sim_plant_set) */
    unsigned sim_plant_set;        /* bit i: PLANT key i given in [sim.plant] */
    int sim_u_ss_set;              /* [sim] u_ss_coeffs given (else [actuator]'s) */
    int sim_k_m_set;               /* [sim] k_m given (else [actuator]'s) */
    plant_params_t sim_plant;      /* the twin's mechanics: [plant] with [sim.plant] on top */
    int n_sources;
    char sources[CONFIG_MAX_FILES][CONFIG_PATH_MAX];
} target_config_t;

/* The defaults, then each file in order; validated. Returns 0, or -1 with a one-line `err`
 * ("config: unknown key 'rig.foo'", "config: file not found: x.toml"). */
int config_load(target_config_t *cfg, const char *const *paths, int n_paths, char *err, size_t errlen);

/* The effective configuration as JSON (the same tables and keys as twomass's Config.to_dict()). */
void config_write_json(FILE *out, const target_config_t *cfg);

/* u_d = (m + M) g R / Psi [V]: the voltage that compensates gravity */
double config_gravity_feedforward_V(const plant_params_t *p);

#endif
