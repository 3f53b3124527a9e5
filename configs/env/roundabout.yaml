# veteranad/roundabout-v0: two-lane roundabout, the ego enters from the south and takes an exit.
exits: [exr, nxr, wxr]        # east (right), north (straight), west (left); one per seed
vehicles_count: 8
duration: 25                  # [s]
ego_speed: 8.0                # [m/s]
exit_length: 30.0             # [m] driven into the exit road to complete the route
