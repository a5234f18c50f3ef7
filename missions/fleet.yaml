# Two vehicles at once in one room, each with its own VIO frame and its own relocd, linked over
# Zenoh on loopback (docs/fleet.md), and a station that writes the fleet's map. Vehicle 1 maps
# the west of the room; vehicle 2 takes off in the east, in a VIO frame of its own (origin
# where it took off, turned 90 degrees), and flies west into what vehicle 1 has mapped. Its
# first views of that area must put its output into vehicle 1's frame (one reset_counter
# step), so that waypoints mean the same place on both vehicles. The station is off from 8 s
# to 38 s and catches up when it starts again; after the fleet lands, a third flight loads the
# station's map as its prior map and must relocalize in it.
#
#   relocd sitl missions/fleet.yaml --out build/sitl/fleet
name: fleet
camera_rate_hz: 20
scene:
  room_size_m: [8.0, 6.0, 3.0]
  seed: 1
  boxes: 3
  pillars: 2
render:
  seed: 3
  noise_std_dn: 1.5
  exposure_jitter: 0.05
# Vehicle 1: the west half.
trajectory:
  waypoints:
    - {t_s: 0.0, position_m: [2.0, 3.0, 1.3], yaw_deg: 180}
    - {t_s: 4.0, position_m: [2.0, 1.8, 1.3], yaw_deg: 225}
    - {t_s: 8.0, position_m: [3.0, 1.5, 1.5], yaw_deg: 270}
    - {t_s: 12.0, position_m: [3.4, 3.0, 1.4], yaw_deg: 200}
    - {t_s: 16.0, position_m: [2.5, 4.2, 1.4], yaw_deg: 120}
    - {t_s: 20.0, position_m: [2.0, 3.2, 1.3], yaw_deg: 180}
    - {t_s: 26.0, position_m: [3.6, 2.2, 1.4], yaw_deg: 300}
    - {t_s: 32.0, position_m: [4.5, 3.6, 1.5], yaw_deg: 60}
    - {t_s: 38.0, position_m: [3.0, 4.4, 1.4], yaw_deg: 150}
    - {t_s: 44.0, position_m: [2.2, 3.0, 1.3], yaw_deg: 200}
fleet:
  first_id: 1
  station: true
  station_off_s: [8.0, 38.0]
  prior_map_flight: true
  vehicles:
    # Vehicle 2: the east first, then the west that vehicle 1 mapped.
    - id: 2
      vio_frame: {origin_m: [6.5, 3.0, 0.0], yaw_deg: 90}
      waypoints:
        - {t_s: 0.0, position_m: [6.5, 3.0, 1.4], yaw_deg: 0}
        - {t_s: 4.0, position_m: [6.2, 4.5, 1.4], yaw_deg: 60}
        - {t_s: 8.0, position_m: [5.0, 4.0, 1.5], yaw_deg: 150}
        - {t_s: 12.0, position_m: [3.0, 3.2, 1.4], yaw_deg: 190}
        - {t_s: 16.0, position_m: [2.2, 2.0, 1.3], yaw_deg: 230}
        - {t_s: 20.0, position_m: [3.0, 1.6, 1.5], yaw_deg: 270}
        - {t_s: 26.0, position_m: [4.6, 1.8, 1.4], yaw_deg: 340}
        - {t_s: 32.0, position_m: [6.0, 3.0, 1.5], yaw_deg: 40}
        - {t_s: 38.0, position_m: [5.0, 4.5, 1.4], yaw_deg: 160}
        - {t_s: 44.0, position_m: [3.2, 3.4, 1.4], yaw_deg: 200}
params:
  fleet:
    max_peer_frames: 4
