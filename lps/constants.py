"""Thesis constants, in one place.

Every figure here is quoted from the thesis (section in the comment). SI units unless the name says
otherwise (``_mm`` for the sensor, ``_deg`` for angles given in degrees).
"""

from __future__ import annotations

import math

# --- Emission (section 3.1.1, Eq. 3.1) ---------------------------------------------------------
CARRIER_HZ = 25_000.0             # f_c, BPSK carrier
SAMPLE_RATE_HZ = 250_000.0        # f_s
SAMPLES_PER_PERIOD = 10           # M = f_s / f_c
PERIODS_PER_CHIP = 1              # N_c
LS_SHIFT_SAMPLES = 10             # delay of code i+1 after code i, LS codes (section 3.2)
KASAMI_SHIFT_SAMPLES = 5          # the same for Kasami codes (M / 2)
LS_DEFAULT_LENGTH = 1151
KASAMI_DEFAULT_LENGTH = 1023

# --- Synchronisation beacon (section 3.1) -------------------------------------------------------
SYNC_PERIOD_S = 0.5
SYNC_BURST_S = 1e-3
SYNC_CARRIER_HZ = 455_000.0

# --- LEDs (section 3.1.1) -----------------------------------------------------------------------
VISIBLE_LED_POWER_W = 1.5
VISIBLE_LED_BEAM_ANGLE_DEG = 120.0
IR_LED_BEAM_ANGLE_DEG = 150.0
IR_WAVELENGTH_M = 850e-9

# --- QADA receiver (sections 3.1.2, 4.2, 6.1) ---------------------------------------------------
QADA_RADIUS_MM = 3.9                       # QP50-6-18u-TO8
QADA_AREA_MM2 = 11.78                      # effective area
RESPONSIVITY_VISIBLE_A_PER_W = 0.40        # at 625 nm
RESPONSIVITY_IR_A_PER_W = 0.65             # at 950 nm
NOISE_DENSITY_V_PER_SQRT_HZ = 15e-9
LINEAR_APERTURE_SIDE_MM = math.sqrt(QADA_RADIUS_MM**2 / 2)  # 2.75 mm: l <= r / sqrt(2) keeps Eq. 4.23 exact
LARGE_APERTURE_SIDE_MM = 7.8               # the non-linear case (section 4.2.1)
APERTURE_HEIGHT_MM = 2.6                   # h_ap of the experimental receiver (section 6.1)

# --- Front end (section 3.1.2) ------------------------------------------------------------------
BANDPASS_LOW_HZ = 2_000.0
BANDPASS_HIGH_HZ = 75_000.0
ADC_BITS = 12
ADC_FULL_SCALE = 4000                      # 4096 reduced to 4000 for safety
# AGC of the digital potentiometer: (upper amplitude bound of the range, StepValue increment)
AGC_RANGES = ((3000, 20), (3500, 10), (4000, 1))

# --- Scenarios (Tables 3.1 / 4.1 and 4.2) -------------------------------------------------------
TABLE_3_1_BEACONS_M = (
    (1.33, 0.66, 3.40),
    (1.33, 1.33, 3.40),
    (0.66, 1.33, 3.40),
    (0.66, 0.66, 3.40),
)
TABLE_4_2_BEACONS_M = tuple((x, y, 2.0) for x, y, _ in TABLE_3_1_BEACONS_M)
SIMULATION_SNR_DB = 10.0                   # "typical values of SNR in the environment"

# --- Calibration experiment (section 6.2.2) -----------------------------------------------------
CALIBRATED_H_AP_MM = 2.55
CALIBRATED_CENTRE_MM = (0.055, -0.035)
CALIBRATED_LAMBDA = 1.25
CALIBRATED_DELTA_RAD = 0.1

# --- Ultrasonic LPS (section 6.3) ---------------------------------------------------------------
US_CARRIER_HZ = 41_667.0
US_SAMPLE_RATE_HZ = 100_000.0
US_CODE_LENGTH = 255
US_PERIODS_PER_CHIP = 2
US_ADC_BITS = 8
FUSION_OUTLIER_DISTANCE_M = 0.35
ROBOT_SPEED_M_S = 0.15

# --- Ultrasonic LPS and IR/US fusion: derived and modelling constants (section 6.3) ------------
# Added by the fusion module. Thesis figures are marked "thesis"; the rest are modelling choices,
# documented where they are used (lps/fusion/ultrasonic.py, lps/fusion/kalman.py).
US_CODE_BITS = 8                           # Kasami-255 = small set of degree 8 (16 codes)
US_CHIP_S = US_PERIODS_PER_CHIP / US_CARRIER_HZ      # 48 us: one BPSK symbol = two carrier periods
US_EMISSION_S = US_CODE_LENGTH * US_CHIP_S           # 12.24 ms (thesis: "12.24 ms")
IR_EMISSION_S = 46.3e-3                    # thesis: length of the IR coded signal
SPEED_OF_SOUND_0C_M_S = 331.3              # c = 331.3 * sqrt(1 + T / 273.15)
US_DEFAULT_TEMPERATURE_C = 20.0
US_DEFAULT_HUMIDITY_PCT = 50.0
# ISO 9613-1 atmospheric absorption at 41.667 kHz, 20 degC, 50 % RH, 101.325 kPa (computed by
# lps.fusion.ultrasonic.atmospheric_absorption_db_per_m; 1.32 dB/m at 40 kHz).
US_ABSORPTION_DB_PER_M = 1.378
US_RANGE_SIGMA_M = 0.01                    # default range sigma when a fix has no redundancy
SCENARIO2_ROOM_SIZE_M = (4.0, 4.0, 3.4)    # thesis: 4 x 4 m room, IR beacons on the ceiling at 3.4 m
SCENARIO2_IR_CELL_SIDE_M = 1.25            # thesis: IR beacons on a 1.25 m square at the room centre
ROBOT_OUTER_SQUARE_M = 3.0                 # thesis: outer trajectory, a square of 3 m side
ROBOT_INNER_AREA_M = 2.0                   # thesis: inner trajectory within 2 x 2 m
FUSION_SIGMA2_M2 = 1e-2                    # thesis Eqs. 6.3-6.5: sigma^2 of Q, P0, R
FUSION_FALLBACK_HISTORY = 4                # thesis: both outliers -> mean of the previous four solutions
FUSION_CHI2_99_2DOF = 9.21                 # 99 % quantile of chi-square with 2 dof (Mahalanobis gate)
FUSION_THESIS_P90_OUTER_M = 0.13           # thesis Fig. 6.26: KF error below 13 cm in 90 % (outer)
FUSION_THESIS_P90_INNER_M = 0.07           # thesis Fig. 6.27: KF error below 7 cm in 90 % (inner)
FUSION_THESIS_BOTH_OUTLIER_FRACTION = {"outer": 0.0637, "inner": 0.0082}
