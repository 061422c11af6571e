# Two frames of a phantom test split, kept because on them the registration's depth search, judged by the
# residual over the region alone, took the screw 2.7x too near and the network's pose stood (ADD-S 70.6 and
# 197 mm). Made by: bench/train.py --budget-min 60 --plan screw_train.yaml --test-plan screw_phantom_test.yaml
#   --frames 600 --test-frames 200 --backgrounds 0 --clutter 0.6 (frames 94 and 28 of its test split).
# T_src_from_obj is the simulator's truth; T_network the pose that run's network gave (mm, source frame).
test-p0-00094:
  image: test-p0-00094.png
  image_size: [960, 742]
  K:
  - [3654.632287, 0.0, 479.5]
  - [0.0, 3654.632287, 370.5]
  - [0.0, 0.0, 1.0]
  T_src_from_obj:
  - [0.542913034, 0.673495356, 0.501646731, 5.801274583]
  - [0.691825049, -0.697309456, 0.187450327, -22.91352006]
  - [0.476049933, 0.245282548, -0.84451935, 784.3588032]
  - [0.0, 0.0, 0.0, 1.0]
  T_network:
  - [0.825239089, 0.284103957, 0.488124357, 6.863397636]
  - [0.199741907, -0.955225779, 0.218281657, -27.03591441]
  - [0.528283651, -0.082635666, -0.845037118, 875.60654337]
  - [0.0, 0.0, 0.0, 1.0]
test-p0-00028:
  image: test-p0-00028.png
  image_size: [960, 742]
  K:
  - [3357.241072, 0.0, 479.5]
  - [0.0, 3357.241072, 370.5]
  - [0.0, 0.0, 1.0]
  T_src_from_obj:
  - [0.051426371, -0.945994527, -0.320077621, 29.96396167]
  - [-0.778952354, -0.238565413, 0.579930836, -5.359615589]
  - [-0.624970847, 0.219501478, -0.749153217, 765.2571011]
  - [0.0, 0.0, 0.0, 1.0]
  T_network:
  - [-0.276915414, 0.920590718, -0.275373535, 38.111354388]
  - [0.73205078, 0.387753187, 0.560133128, -4.484652675]
  - [0.622430324, -0.046477914, -0.781293988, 982.239622855]
  - [0.0, 0.0, 0.0, 1.0]
