# The hand-path forecast of one intentd prediction (intentd protocol v1, PROTOCOL.md 4.4 "forecast").
# G goals, S steps of dt after the answered hand sample's time; arrays are row-major.

float64 dt                     # s, time step between forecast points
uint32 goals                   # G, the length of Prediction.ids
uint32 steps                   # S
float64[] mean                 # m, G x S x 3: per-goal mean hand path (goal, step, xyz)
float64[] cov                  # m^2, G x S x 3 x 3: per-goal, per-step position covariance; empty when not sent
geometry_msgs/Point[] mixture  # m, S points: the prob-weighted mean path
