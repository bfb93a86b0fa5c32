# parameters for backend_node (ros2 run robust_backend backend_node --ros-args --params-file config/backend.yaml)
