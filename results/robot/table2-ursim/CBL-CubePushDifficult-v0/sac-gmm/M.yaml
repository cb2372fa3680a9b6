base:
  id: 2
  length: 0.08
  pose_in_base:
  - - 1.0
    - 0.0
    - 0.0
    - 0.55
  - - 0.0
    - 1.0
    - 0.0
    - 0.16
  - - 0.0
    - 0.0
    - 1.0
    - 0.0005
  - - 0.0
    - 0.0
    - 0.0
    - 1.0
dictionary: DICT_4X4_50
end_effector:
  id: 1
  length: 0.04
object:
  id: 4
  length: 0.032
obstacle:
  id: 3
  length: 0.08
