/* Numeric constants shared by the signal chain and the twin. */
#ifndef TM_NUMERIC_H
#define TM_NUMERIC_H

#define TM_PI 3.14159265358979323846 /* the double nearest pi: numpy's np.pi, Python's math.pi */
#define TM_TWO_PI (2.0 * TM_PI)
#define NS_PER_S 1000000000LL
#define US_PER_S 1e6

#endif
