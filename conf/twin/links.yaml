# python -m flock_torchrl.twin.links --config conf/twin/links.yaml [key=value ...]
n_agents: 6               # one relay per UAV
listen_host: 127.0.0.1    # the fleet sends here ...
listen_base_port: 14560   # ... UAV i to listen_base_port + i (point the fleet's twin_base_port here); 0: any free
twin_host: 127.0.0.1      # relay i forwards to twin_host:twin_base_port + i
twin_base_port: 14540
twin_ports: []            # explicit twin ports, overriding twin_base_port
seed: 0                   # seeds every direction's random stream (with the UAV index and direction)
events_path: null         # JSON-lines event log
clock_from_first_datagram: false  # window times count from the fleet's first datagram, not the relay start
uplink:                   # fleet -> twin (telemetry); the same keys for downlink
  latency_s: 0.0          # one-way delay
  jitter_s: 0.0           # extra delay, uniform in [0, jitter_s]
  loss: 0.0               # i.i.d. loss probability (Gilbert-Elliott good state)
  burst_enter: 0.0        # P(good -> bad) per datagram
  burst_exit: 1.0         # P(bad -> good) per datagram; mean burst length 1 / burst_exit
  burst_loss: 1.0         # loss probability in the bad state
  reorder: 0.0            # probability a datagram is held back ...
  reorder_delay_s: 0.0    # ... by this much
  corrupt: 0.0            # probability of one flipped bit
  truncate: 0.0           # probability of a cut datagram
  outages: []             # [[start_s, end_s], ...]: everything dropped
  loss_windows: []        # [[start_s, end_s, p], ...]: loss p inside the window
downlink:                 # twin -> fleet (set-points)
  latency_s: 0.0
  jitter_s: 0.0
  loss: 0.0
  burst_enter: 0.0
  burst_exit: 1.0
  burst_loss: 1.0
  reorder: 0.0
  reorder_delay_s: 0.0
  corrupt: 0.0
  truncate: 0.0
  outages: []
  loss_windows: []
