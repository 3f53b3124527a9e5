# veteranad/intersection-v0: unsignalized four-way crossing, the ego comes from the south.
destinations: [o1, o2, o3]    # left, straight, right; one per seed
initial_vehicle_count: 10
spawn_probability: 0.6        # per 0.5 s step, a new vehicle at an entry
duration: 20                  # [s]
ego_speed: 8.0                # [m/s]
exit_length: 25.0             # [m] driven into the exit road to complete the route
