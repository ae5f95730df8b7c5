# persense: the paper's method with every value it uses.
# "paper" marks a value from Shin, Garcia & Alvarez, Table 1 or the text;
# "ours" marks our choice where the paper leaves it open (see docs/defaults.md).
# These are also the embedded defaults: running without --config gives the same values.

map:
  seed: 0                      # ours: the generated city's seed
  manhattan:
    blocks_x: 10               # paper: 10 x 10 blocks
    blocks_y: 10
    pitch: 100.0               # paper: 80 m lot + 20 m road
    road_width: 20.0           # paper: R_W = 20 m
    building_density: 0.6      # paper: rho_b = 60 %
    building_height: 50.0      # paper: 50 m
    occupancy: 0.64            # paper: F_b = 80 %, read as 80 % of the lot's side (0.8^2 of its area); calibrated, docs/defaults.md
    cell_size: 10.0            # paper: 10 m
    oneway_fraction: 0.3       # ours: 30 % one-way, graph kept strongly connected

planner:
  dt: 1.0                      # paper: time step 1 s
  uav:
    speed: 29.0                # paper: UAV constant velocity 29 m/s
    r_min: 100.0               # paper: minimum turning radius 100 m
    altitudes: [100.0, 110.0]  # paper: 100 m; ours: the second UAV 10 m higher
  target:
    v1: 22.0                   # paper: no turn above V1
    v2: 18.0                   # paper: no U-turn above V2
    v3: 4.0                    # paper: slower counts as V3
    v_max: 25.0                # ours: v_T,max
    r_min: 10.0                # ours: R_min^T
    accel_max: 3.0             # ours: +-3 m/s^2
  sensor:
    range: 400.0               # ours: R_C
    sigma: 3.0                 # ours: detection noise, 1 sigma per axis
  prediction:
    level: all                 # none | dynamics | road | all
    n_sim: 100                 # ours: N_sim
    horizon: 7                 # paper: t* = 7 time steps
    midblock_uturn_prob: 0.02  # ours: per-step U-turn probability between intersections
    k_reduction: 0.95          # paper: K of Eq. 31
    gamma: 3                   # ours: infraction threshold of Eq. 33
    turn_ratio_threshold: 0.85 # paper: Eq. 38 applies from T_r = 0.85
    intersection_radius: 10.0  # ours: "at an intersection" within half a road width
    shortest_path_min_legs: 0  # paper: Eq. 34 as written; N > 0 (ours) needs N legs of exact shortest route
    carry_after: 30.0          # ours: lost this long (s), continue the last prediction instead of redrawing it; null: never
    cooperative:               # ours, all of it: the cooperative planner's prediction (docs/prediction.md)
      braking: true            # Eq. 27 at the slowest arrival speed braking at accel_max reaches
      traffic_rules_weight: 1.0    # A_i multipliers; 1 is the paper's refinement
      shortest_path_weight: 0.0    # off: Eq. 34 fires on half the steps of any target
      decelerating_weight: 1.0
      high_turn_ratio_weight: 1.0
      decelerating_ahead: true  # the decelerating pattern speaks of the next node only
  guidance:
    planner: paper
    rate_fractions: [-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0]  # paper: Eq. 49
    w1: 1.0                    # ours: visibility loss weight
    w2: 0.01                   # ours: control effort, normalised by u_max^2; calibrated against Table 2, docs/defaults.md
    w3: 10.0                   # ours: collision penalty weight
    d_min: 50.0                # ours: Eq. 54 d_min
    delta_d: 40.0              # ours: Eq. 54 delta d
    tie_break: true            # ours: the documented fix; false is the strict paper
    tie_break_weight: 1.0      # ours
    exhaustive_max_uavs: 3     # ours: exhaustive 9^N search up to 3 UAVs, coordinate descent beyond
    cooperative:               # ours, all of it: the planner "cooperative" (docs/cooperative.md)
      segment_steps: [4, 8]    # two constant-rate segments, horizon 12 s
      segment_fractions: [[-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0],
                          [-1.0, -0.5, 0.0, 0.5, 1.0]]
      discount: 1.0            # weight of horizon step m: discount^m
      redundancy_weight: 0.3   # each UAV's own loss, beside the joint one
      terminal_weight: 1.0     # distance of the lead point to the last predicted step
      terminal_lead: 100.0     # m ahead of the final position along the final heading
      terminal_radius: 100.0   # m counted as zero
      control_weight: 0.02     # on (u / u_max)^2 per step
      entry_grid: 20.0         # m, predicted cells merged into squares of this side
      warm_start: true         # the previous plan moved on by one step
      joint_terminal_weight: 1.0  # distance from the last predicted cells to the nearest lead point

vehicle:
  airspeed: 29.0               # paper: 29 m/s
  roll_tau: 0.5                # ours: roll time constant, s
  bank_limit_deg: 45.0         # ArduPlane ROLL_LIMIT_DEG default
  physics_hz: 50.0             # ours: fixed physics rate
  climb_rate: 5.0              # ours: m/s
  loiter_radius: 100.0         # ours: LOITER radius = R_min

scenario:
  duration: 300.0              # ours: 300 s per scenario
  n_uavs: 2                    # paper: 2 UAVs
  start_distance: [150.0, 300.0]  # ours: UAVs start 150-300 m from the target
  record_length: 10            # ours: passages in the initial behavioural record
  target:                      # the SIMULATED target (truth); planner.target is the planner's model of it
    v1: 22.0                   # paper: no turn above V1
    v2: 18.0                   # paper: no U-turn above V2
    v3: 4.0                    # paper: V3
    r_min: 10.0                # ours: R_min^T
    v_max: 25.0                # ours: top speed; must not exceed planner.target.v_max
    accel_max: 3.0             # ours: m/s^2; must not exceed planner.target.accel_max
    decel_max: 3.0             # ours: braking, m/s^2; likewise
    lateral_accel_max: 48.4    # ours: V1^2 / R_min^T
    manoeuvre_speed_margin: 1.0  # ours: turns planned this far below V1 / V2, m/s
    cruise_speed_range: [5.0, 25.0]       # ours: every behaviour but decelerating, m/s, drawn per block
    fast_cruise_speed_range: [23.5, 25.0] # ours: decelerating's one cruise speed, above V1
    decision_distance: 40.0    # ours: m before an intersection the manoeuvre is chosen
    approach_window: 50.0      # ours: m over which the approach speed is measured
    deceleration_threshold: 1.0  # ours: m/s slower at the node than approaching = decelerated
    stop_probability: 0.05     # ours: per block, every behaviour but decelerating
    stop_duration_range: [2.0, 15.0]  # ours: s
    stop_clearance: 10.0       # ours: stops keep this far from the block's ends, m
    midblock_uturn_probability: 0.1   # ours: per block, random only
    turn_probability: 0.95     # ours: high_turn_ratio turns where it may go on
    min_turn_ratio: 0.9        # ours: high_turn_ratio's floor
    integration_step: 0.05     # ours: s, <= 0.1
