# veteranad/roundabout-v0: two-lane roundabout, the ego enters from the south and takes an exit.
exits: [exr, nxr, wxr]        # east (right), north (straight), west (left); one per seed
vehicles_count: 8
duration: 25                  # [s]
ego_speed: 8.0                # [m/s]
exit_length: 30.0             # [m] driven into the exit road to complete the route
lane_departure:               # the ring has two lanes and PDM-Closed changes between them: the nearest lane is the
  reference: lanes            # reference, with the limit beyond a lane change's 2 m
  max_distance: 2.5           # [m]
  max_heading: 60.0           # [deg] where the nearest lane passes from entry to ring to exit, the expert's heading
                              # is up to 43 degrees off it (8 test seeds)
