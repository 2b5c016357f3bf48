# A fault scenario for `./fleet up --faults examples/faults.yaml` (times in sim seconds; a
# decision step is 2 s, real time runs 10x faster by default). See docs/faults.md.
faults:
  - {at_s: 60,  kind: link_cut,     usv: 2, duration_s: 30}             # shore radio link of usv 2 down
  - {at_s: 90,  kind: link_degrade, usv: 1, duration_s: 60, loss: 0.3, bandwidth_bps: 1200}
  - {at_s: 120, kind: kill,         process: policy-3}                  # the supervisor restarts it
  - {at_s: 150, kind: sensor_drop,  usv: 4, stream: sonar, duration_s: 40}
  - {at_s: 200, kind: sensor_delay, usv: 5, stream: camera, delay_s: 1.5, duration_s: 40}
  - {at_s: 260, kind: vessel_cut,   usv: 1, duration_s: 30}             # Zenoh transport sim <-> usv 1
  - {at_s: 320, kind: restart,      process: shore}                     # rebuilds its picture from beacons
