# backend_node parameters, with their defaults (generated from robust_backend/live/parameters.py).
#   backend_node --ros-args --params-file config/backend.yaml [-p mode:=sc]
# Applies to a node named backend_node in any namespace; for a renamed node use '/**:'.
# [ro] = read-only: set it at startup (file or -p), a change needs a restart.
/**/backend_node:
  ros__parameters:
    # [ro] robust mode deciding loop closures (restart to change); consensus | dcs | gauss | mm | rrr | sc
    mode: "gauss"
    # [ro] 2 = SE(2) graph, 3 = SE(3); [2, 3]
    dim: 2
    # frame_id of path and markers
    map_frame: "map"
    # [ro] keyframes per iSAM2 update; groups are cut by keyframe count, as offline; [1, 100000]
    update_every: 10
    # [ro] history of the two input subscriptions: 0 = keep all (a burst loses nothing: the writer waits), N = keep-last N (the decision topics keep-last this, 10000 when 0); [0, 1000000]
    qos_depth: 0
    # s; minimum time between path/markers messages (0 = every update; always published after an idle flush); [0.0, 3600.0]
    publish_period: 0.5
    # s; when no edge arrived for this long, fold whatever is queued (bounds the latency at the end of a stream); [0.01, 3600.0]
    flush_timeout: 1.0
    # s; how long a complete group waits for loop closures still in flight on the other topic (unless a later loop closure already arrived; time spent in updates does not count); [0.0, 60.0]
    reorder_window: 0.2
    # s; how long a loop closure naming a keyframe not created yet waits for odometry: it is refused as future_keyframe once odometry continues from a keyframe stamped after it, or once no odometry edge arrived for this long since it came; odometry from a keyframe not created yet waits as long (time spent in updates does not count); [0.0, 3600.0]
    hold_timeout: 10.0
    # [ro] edges held at most while they wait for a keyframe (loop closures and odometry from a keyframe not created yet); beyond it the oldest is refused as hold_overflow; [1, 100000000]
    max_held: 100000
    # [ro] m and rad; when odometry stays stalled behind a lost message for hold_timeout, the chain's head is joined to where odometry goes on by a step the map does not know (one odometry_gap warning; loop closures across it place what follows). Above 0: also the guess that the robot moved one step there, as a loop closure of this sigma the robust mode decides (gauss takes it even where the robot was carried); [0.0, 1000000.0]
    gap_sigma: 0.0
    # [ro] s; odometry from the chain's head stamped further after it waits hold_timeout before it goes in (it may be a dead end: refused as not_chain if the chain goes on without it); [0.0, 1000000000.0]
    odometry_stamp_jump: 60.0
    # s; period of the diagnostics message; [0.01, 3600.0]
    diagnostics_period: 1.0
    # directory ~/save writes to ('' = $ROS_HOME/robust_backend, default ~/.ros/robust_backend)
    output_dir: ""
    # [ro] file (JSON, graph g2o beside it) the node keeps its graph and decisions in, written atomically every persist_period and on shutdown ('' = off)
    persist_path: ""
    # s; how often the graph is persisted while it changes; [0.05, 86400.0]
    persist_period: 5.0
    # [ro] start from this persisted graph (a persist_path file; a missing file means start empty) ('' = start empty)
    initial_graph: ""
    # [ro] broadcast map_frame -> the odom frame on /tf with every pose (needs tf2_msgs importable; else one info line and off)
    publish_tf: true
    isam2:
      # [ro] iSAM2 relinearization threshold; [0.0, 100.0]
      relinearize_threshold: 0.1
      # [ro] iSAM2 relinearize every N updates; [1, 1000]
      relinearize_skip: 1
      # [ro] extra iSAM2 iterations after an update that added or removed loop closures; [0, 100]
      extra_iterations: 2
      # [ro] at most this many full relinearisations (batch Gauss-Newton steps over the whole graph) when the queue is flushed (end of stream, idle) and the graph changed: iSAM2's threshold leaves the robust modes' many small moves unconverged (0 = off); [0, 1000]
      final_relinearizations: 50
      # [ro] m; the final relinearisations stop when no keyframe moved more than this in a pass; [0.0, 100.0]
      final_tolerance: 0.001
      # [ro] ... or when the objective changed by less than this share of itself in a pass; [0.0, 1.0]
      final_error_tolerance: 1.0e-06
      # [ro] after the final relinearisations, solve the graph again from the odometry guess (as a batch solver starts) and keep the solution of lower objective (costs a second solve per flush)
      final_restart: false
    markers:
      # m; width of the loop-closure lines; [0.0, 100.0]
      line_width: 0.05
    keyframe:
      # [ro] m; from the odom input, a keyframe when the robot moved this far since the last one; [1.0e-06, 1000000.0]
      distance: 1.0
      # [ro] rad; ... or turned this much; [1.0e-06, 1000000.0]
      angle: 0.5
      # [ro] s; ... or this long passed (0 = off); [0.0, 1000000.0]
      period: 0.0
      # [ro] m, m, m, rad, rad, rad (x, y, z, rot x, rot y, rot z); sigmas of an odometry edge the node makes when the odom messages' covariance does not grow between the two keyframes (2D reads x, y, rot z); [1.0e-09, 1000000.0] each
      odometry_sigmas: [0.05, 0.05, 0.05, 0.02, 0.02, 0.02]
      # [ro] odom messages kept to look up the pose at a loop closure's stamp; [2, 100000000]
      history: 100000
      # [ro] s; a loop closure naming a time odometry has not reached waits while odometry arrives, and is refused as stamp_too_new once none arrived for this long (at most 10x this in all); one naming a time after the newest keyframe waits, by the odometry's clock, until a keyframe at or after it is made or the odometry has gone on past it longer than the newest keyframe lies before it (then the newest; the newest too once odometry is silent this long); [0.0, 3600.0]
      stamp_wait: 5.0
      # [ro] loop closures by stamp waiting at most; beyond it the oldest is refused as stamp_wait_overflow; [1, 100000000]
      max_waiting: 10000
    sc:
      # [ro] SC switch prior sigma Xi (paper: 1)
      xi: 1.0
      # [ro] SC: a loop closure is accepted iff its switch weight >= this
      threshold: 0.5
      # [ro] SC switch function: linear (paper) | sigmoid
      switch_function: "linear"
    mm:
      # [ro] MM weight of the null (outlier) component (paper: 0.01)
      weight: 0.01
      # [ro] MM information scale of the null component (paper: 1e-12)
      scale: 1.0e-12
    dcs:
      # [ro] DCS kernel parameter Phi
      phi: 1.0
      # [ro] DCS: a loop closure is accepted iff its scale >= this
      threshold: 0.5
    rrr:
      # [ro] RRR cluster window in keyframes (< 0: 10 s * odometry_rate / place_recognition_rate)
      cluster_window: -1
      # [ro] RRR: odometry rate in Hz (paper Table II; 0 = every loop closure its own cluster)
      odometry_rate: 5.0
      # [ro] RRR: place recognition rate in Hz (paper Table II)
      place_recognition_rate: 1.0
      # [ro] RRR: quantile of the chi2 bounds of every test
      chi2_quantile: 0.95
      # [ro] RRR: Gauss-Newton iterations of the intra-cluster solve
      intra_iterations: 4
      # [ro] RRR: Gauss-Newton iterations of the joint (inter-cluster) solve
      joint_iterations: 4
      # [ro] RRR joint test: rrr (paper) | sum | candidates | each (robust/rrr.py)
      joint_test: "rrr"
      # [ro] RRR: a failed joint test drops the worst cluster (paper) | every incompatible candidate at once
      joint_drop: "worst"
      # [ro] RRR: updates between joint tests (1 = every update; more: fewer, larger joint tests)
      joint_every: 1
      # [ro] RRR: a failed intra test rejects its cluster (0, paper) or drops the worst link and tests the rest again, at most this many times
      intra_drops: 0
      # [ro] RRR: clusters entering a test per update (bounds the work)
      max_clusters_per_update: 10
      # [ro] RRR: joint solves per update (bounds the work)
      max_solves_per_update: 4
      # [ro] RRR: a rejected cluster is re-tested once its chi2 at the estimate fell below this share
      retest_ratio: 0.5
      # [ro] RRR intra test odometry: composed (first order, checked) | full (paper)
      intra_odometry: "composed"
      # [ro] RRR: at a flush also solve the final graph from the odometry guess, as RRR's batch solve does, and keep the lower error (isam2.final_restart for this mode)
      final_restart: true
      # [ro] RRR: run half of a batch of intra tests in a second process (same verdicts; with joint_every > 1 they wait for the joint test and run there as one batch)
      intra_worker: true
    consensus:
      # [ro] consensus: chi2 quantile of every test (agree, pairwise, map)
      quantile: 0.999
      # [ro] consensus: a loop closure agreeing with the estimate within its covariance x this goes in
      agree_scale: 4.0
      # [ro] consensus: keyframes within which loop closures of one revisit are grouped
      window: 10
      # [ro] consensus: mutually consistent loop closures a set needs before the map test
      min_support: 3
      # [ro] consensus: the map is loose where it knows a relative position only to more than this many odometry steps
      loose_steps: 5.0
      # [ro] consensus: members the lone pool's consistent set needs (twice that: a set revoking others along a loose path)
      loose_support: 6
      # [ro] consensus: members one revisit's consistent set needs to pass against a loose map path (loose_support while the stream shows over 3 rejected loop closures per accepted one)
      run_support: 4
      # [ro] consensus: degrees of freedom at 1 in the variance factor the tests scale their bounds by
      scale_prior_dof: 5.0
      # [ro] consensus: the front-ends' covariances are this many times too small (variance; 1: as stated); the variance factor's ceiling
      noise_scale: 1.0
      # [ro] consensus: at the end of the stream an accepted loop closure whose chi2 exceeds the soften_quantile of chi2(dof) gets a Huber kernel (k = its square root)
      soften: true
      # [ro] consensus: the chi2 quantile above which soften puts a Huber kernel on an accepted loop closure (0.85: 5.32 at 3 dof, 9.45 at 6; times the variance factor where noise_scale lets it above 1)
      soften_quantile: 0.85
      # [ro] consensus: at the end of the stream, where the accepted set contradicts itself in a graph of at most 1000 keyframes, a best-first search from the odometry may replace it
      search: true
