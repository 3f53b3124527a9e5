# veteranad/highway-v0: dense multi-lane highway, route straight ahead.
lanes_count: 4
vehicles_count: 30
vehicles_density: 1.5
route_length: 700             # [m]
duration: 45                  # [s]
ego_speed: 25.0               # [m/s] at reset
speed_limit: 30.0             # [m/s]
lane_departure:               # lane changes are part of driving here: the nearest lane is the reference, and a lane
  reference: lanes            # change passes 2 m from both centrelines, so the limit sits beyond it
  max_distance: 2.5           # [m]
