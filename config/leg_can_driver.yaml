# leg_can_driver on the robot: two SocketCAN channels, three legs each.
# `ros2 run bitnaza_drivers leg_can_driver --ros-args --params-file config/leg_can_driver.yaml`
#
# Only what differs from the defaults or what depends on the wiring and the drives is here;
# every parameter, its default and its range: docs/leg_can_driver.md ("Parameters"). The
# stop rules (timeouts, velocity clamp, force range, stroke limits) default to the robot's
# limits and are read-only while running: set one here only to narrow it.
leg_can_driver:
  ros__parameters:
    # The adapter and the wiring: one bus per channel, the legs wired to each.
    interface: socketcan         # socketcan, slcan, virtual, pcan, kvaser
    bitrate: 1000000             # [bit/s] as configured on the drives and sensors
    buses:
      channels: ['can0', 'can1']
      legs: ['1,2,3', '4,5,6']
    dbc_file: ''                 # '' = share/bitnaza_drivers/config/legs.dbc; other sensors: own DBC
    # The drives: units and mode as their manual gives them.
    counts_per_metre: 1000000.0  # drive position units per metre (velocity: per m/s)
    rated_torque_nm: 1.0         # torque actual is per mille of this
    mode: csv                    # csv (0x6060 = 9) or pv (3)
    master_node_id: 127          # node id of our heartbeat, consumed by the drives (0x1016:1)
    # Vendor guards, written after the standard ones, read back and compared, e.g. an RPDO
    # timeout: drive_sdo_writes: ['0x2010,0,2,20']   ('index,subindex,size,value')
    # > 0: SCHED_FIFO priority of the cycle thread; on the robot 80 with CAP_SYS_NICE or an
    # rtprio limit (docs/leg_can_driver.md), else a warning and normal scheduling.
    cycle_thread_priority: 0
    # A managed node: true (the default) configures (retried until the buses open) and
    # activates by itself; false leaves it unconfigured for an orchestrator
    # (`ros2 lifecycle set /leg_can_driver configure`, then `activate`).
    autostart: true
