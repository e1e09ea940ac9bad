# One intentd prediction: the goal posterior answering one hand sample, and the hand-path forecast
# (intentd protocol v1 "prediction", PROTOCOL.md 4.4; the same fields under the same names).

std_msgs/Header header  # stamp: the daemon's wall clock at publication ("stamp"); frame_id: the workspace frame
string subject          # the person
string goal_set         # the name of the goal set used
float64 t               # s, the answered hand sample's time (the sender's clock)
uint64 seq              # the answered hand sample's sequence number
string[] ids            # goal ids, G of them
float64[] prob          # P(goal | hand samples of this reach), G values summing to 1
string map              # an id of maximal prob (the MAP goal)
float64 entropy         # nats, -sum p log p
string state            # "idle" (no reach in progress; prob is the prior) or "reaching"
float64 proc_us         # us, the daemon's processing time for this sample
bool overrun            # proc_us exceeded the daemon's per-sample budget
bool has_forecast       # false: forecast is empty (the budget or the model allowed none)
Forecast forecast
