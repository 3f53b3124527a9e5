# veteranad/merge-v0: two-lane highway with an on-ramp joining from the right.
highway_vehicles: 6           # vehicles on the main road at reset
ramp_vehicles: 2              # vehicles on the access ramp at reset
route_length: 390             # [m] to the end of the road
duration: 30                  # [s]
ego_speed: 20.0               # [m/s] highway-env merge lanes are limited to 20 m/s
lane_departure:               # lane changes are part of driving here: the nearest lane is the reference, and a lane
  reference: lanes            # change passes 2 m from both centrelines, so the limit sits beyond it
  max_distance: 2.5           # [m]
