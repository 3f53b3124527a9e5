# veteranad/bend-v0 (examples/bend_scenario.py), over configs/env/common.yaml: two lanes, one bend, slow traffic.
vehicles_count: 3             # cars ahead of the ego at reset, one every ~30 m
speed_limit: 20.0             # [m/s]
ego_speed: 15.0               # [m/s] at reset
duration: 40                  # [s]: the ~390 m route behind slow traffic
