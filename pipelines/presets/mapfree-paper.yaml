# mapfree-paper: the paper's scale (460 Map-free scenes mapped -> 920 heads: 450 train the regressor, 10 validate it; 8 GPUs),
# reference hyper-parameters throughout (see docs/architecture.md and the spec).
ray:  # join the cluster the driver runs on (a Ray Job sets RAY_ADDRESS); never a private local Ray
  address: auto
run:
  name: mapfree-paper
  storage: s3://marepo/runs
  # The official extraction's training split (mapfree/train/sXXXXX): scenes 0-459 are mapped in both
  # directions; the paper trains on 450 of them, 0-459 without 200-209, which validate the regressor
  # (train.val_scenes: their shards are held out of training). On the bucket, uploaded with
  # `marepo datasets upload`; each node reads it through its dataset cache (infra/overlays/dataset-volume
  # mounts an EFS copy at /data instead and sets run.dataset=/data/mapfree/train).
  dataset: s3://marepo/datasets/mapfree/train
  layout: mapfree
  train_scenes: [
    s00000, s00001, s00002, s00003, s00004, s00005, s00006, s00007, s00008, s00009,
    s00010, s00011, s00012, s00013, s00014, s00015, s00016, s00017, s00018, s00019,
    s00020, s00021, s00022, s00023, s00024, s00025, s00026, s00027, s00028, s00029,
    s00030, s00031, s00032, s00033, s00034, s00035, s00036, s00037, s00038, s00039,
    s00040, s00041, s00042, s00043, s00044, s00045, s00046, s00047, s00048, s00049,
    s00050, s00051, s00052, s00053, s00054, s00055, s00056, s00057, s00058, s00059,
    s00060, s00061, s00062, s00063, s00064, s00065, s00066, s00067, s00068, s00069,
    s00070, s00071, s00072, s00073, s00074, s00075, s00076, s00077, s00078, s00079,
    s00080, s00081, s00082, s00083, s00084, s00085, s00086, s00087, s00088, s00089,
    s00090, s00091, s00092, s00093, s00094, s00095, s00096, s00097, s00098, s00099,
    s00100, s00101, s00102, s00103, s00104, s00105, s00106, s00107, s00108, s00109,
    s00110, s00111, s00112, s00113, s00114, s00115, s00116, s00117, s00118, s00119,
    s00120, s00121, s00122, s00123, s00124, s00125, s00126, s00127, s00128, s00129,
    s00130, s00131, s00132, s00133, s00134, s00135, s00136, s00137, s00138, s00139,
    s00140, s00141, s00142, s00143, s00144, s00145, s00146, s00147, s00148, s00149,
    s00150, s00151, s00152, s00153, s00154, s00155, s00156, s00157, s00158, s00159,
    s00160, s00161, s00162, s00163, s00164, s00165, s00166, s00167, s00168, s00169,
    s00170, s00171, s00172, s00173, s00174, s00175, s00176, s00177, s00178, s00179,
    s00180, s00181, s00182, s00183, s00184, s00185, s00186, s00187, s00188, s00189,
    s00190, s00191, s00192, s00193, s00194, s00195, s00196, s00197, s00198, s00199,
    s00200, s00201, s00202, s00203, s00204, s00205, s00206, s00207, s00208, s00209,
    s00210, s00211, s00212, s00213, s00214, s00215, s00216, s00217, s00218, s00219,
    s00220, s00221, s00222, s00223, s00224, s00225, s00226, s00227, s00228, s00229,
    s00230, s00231, s00232, s00233, s00234, s00235, s00236, s00237, s00238, s00239,
    s00240, s00241, s00242, s00243, s00244, s00245, s00246, s00247, s00248, s00249,
    s00250, s00251, s00252, s00253, s00254, s00255, s00256, s00257, s00258, s00259,
    s00260, s00261, s00262, s00263, s00264, s00265, s00266, s00267, s00268, s00269,
    s00270, s00271, s00272, s00273, s00274, s00275, s00276, s00277, s00278, s00279,
    s00280, s00281, s00282, s00283, s00284, s00285, s00286, s00287, s00288, s00289,
    s00290, s00291, s00292, s00293, s00294, s00295, s00296, s00297, s00298, s00299,
    s00300, s00301, s00302, s00303, s00304, s00305, s00306, s00307, s00308, s00309,
    s00310, s00311, s00312, s00313, s00314, s00315, s00316, s00317, s00318, s00319,
    s00320, s00321, s00322, s00323, s00324, s00325, s00326, s00327, s00328, s00329,
    s00330, s00331, s00332, s00333, s00334, s00335, s00336, s00337, s00338, s00339,
    s00340, s00341, s00342, s00343, s00344, s00345, s00346, s00347, s00348, s00349,
    s00350, s00351, s00352, s00353, s00354, s00355, s00356, s00357, s00358, s00359,
    s00360, s00361, s00362, s00363, s00364, s00365, s00366, s00367, s00368, s00369,
    s00370, s00371, s00372, s00373, s00374, s00375, s00376, s00377, s00378, s00379,
    s00380, s00381, s00382, s00383, s00384, s00385, s00386, s00387, s00388, s00389,
    s00390, s00391, s00392, s00393, s00394, s00395, s00396, s00397, s00398, s00399,
    s00400, s00401, s00402, s00403, s00404, s00405, s00406, s00407, s00408, s00409,
    s00410, s00411, s00412, s00413, s00414, s00415, s00416, s00417, s00418, s00419,
    s00420, s00421, s00422, s00423, s00424, s00425, s00426, s00427, s00428, s00429,
    s00430, s00431, s00432, s00433, s00434, s00435, s00436, s00437, s00438, s00439,
    s00440, s00441, s00442, s00443, s00444, s00445, s00446, s00447, s00448, s00449,
    s00450, s00451, s00452, s00453, s00454, s00455, s00456, s00457, s00458, s00459
  ]
  # The paper's evaluation: 7-Scenes and Wayspots as ACE's setup scripts prepare them (DSAC* layout:
  # their datasets/ folder uploaded to s3://marepo/datasets/ace, docs/cluster.md), each scene mapped with
  # its own ACE head from the same encoder, then marepo and marepo_S. Read through each node's dataset
  # cache; infra/overlays/dataset-volume reads the EFS copy at /data/ace instead.
  eval_datasets:
    - name: 7scenes
      path: s3://marepo/datasets/ace
      layout: dsac
      scenes: [7scenes_chess, 7scenes_fire, 7scenes_heads, 7scenes_office, 7scenes_pumpkin, 7scenes_redkitchen,
               7scenes_stairs]
    - name: wayspots
      path: s3://marepo/datasets/ace
      layout: dsac
      scenes: [wayspots_bears, wayspots_cubes, wayspots_inscription, wayspots_lawn, wayspots_map,
               wayspots_squarebench, wayspots_statue, wayspots_tendrils, wayspots_therock, wayspots_wintersign]
encoder:  # the released ACE encoder (not committed; the RayJob reads s3://marepo/weights/ace_encoder_pretrained.pt); a missing file is an error naming it (no synthetic fallback)
  path: weights/ace_encoder_pretrained.pt
synth:  # only for a synthetic stand-in of the same size (marepo synth mapfree-paper --set run.dataset=...)
  scenes: 460  # Map-free training scenes
  frames_per_scan: 500  # about 500 mapping + 500 query frames per scene (paper)
  width: 540  # Map-free portrait frames
  height: 720
preprocess:
  short_side: 480  # ACE's reference input size
  # Portrait Map-free frames turned to landscape, as the official marepo data and weights. The official
  # direction is not published; counter-clockwise is what the evidence favours (marepo.image), UNVERIFIED
  # until `marepo datasets orientation --head <released Map-free head> --scene <its scene>` confirms it.
  orientation: landscape_ccw
regressor:  # the paper model and the reference training settings of the official marepo code
  d_model: 256
  nhead: 8
  nlayers: 12
  groups: 3
  rotation: 6d
  optim:
    loss: reference
    batch_size: 64
    epochs: 150
    lr_schedule: one_cycle
    max_lr: 2.0e-3
    jitter_rot_deg: 180.0
    jitter_trans_m: 1.0
    finetune_lr: 1.0e-5
    finetune_epochs: 2
    finetune_batch_size: 8
# Resources: every request below fits the worker groups of infra/ (tests/test_infra.py checks it):
# the map group's nodes have 1 GPU of 24 GB and 7 usable CPUs, the training group's node 8 GPUs of 40 GB and
# 90 CPUs. Devices are `auto`: CUDA wherever Ray granted a GPU, the CPU otherwise.
map:  # 900 heads; one ACE training per GPU (its 8M-entry buffer, 8.3 GB, peaks at twice that while assembled)
  num_cpus: 4
  num_gpus: 1
  resources: {marepo_map: 1}  # only the map group declares it (infra/): never on the 8-GPU train node
  device: auto
generate:  # the paper's 16 variants, 480x640 crops (60x80 maps), fp32 like the reference; two per GPU
  variants: 16
  crop_height: 480
  crop_width: 640
  batch_size: 32
  num_cpus: 3
  num_gpus: 0.5
  resources: {marepo_map: 1}
  device: auto
train:  # 8 GPUs, DDP over NCCL, 8 samples per GPU; validation and checkpoints as the reference
  num_workers: 8
  use_gpu: true
  cpus_per_worker: 7
  resources: {marepo_train: 1}  # only the train group declares it
  placement_strategy: STRICT_PACK  # all 8 workers on the one 8-GPU node, never DDP across map workers
  # The paper's validation scenes, held out of training (their heads and shards are made as for the
  # training scenes), validated every 5 epochs as the reference.
  val_scenes: [s00200, s00201, s00202, s00203, s00204, s00205, s00206, s00207, s00208, s00209]
  val_every_epochs: 5
  checkpoint_every_epochs: 1
  num_to_keep: 3
  # Worker-group failures Ray Train absorbs over the whole run; each resumes from the last checkpoint
  # (at most one epoch lost: ~0.8 h on 8 A100, ~1.6 h on 8 V100). 5-10 days on on-demand nodes see a
  # few node or GPU faults (Xid errors, instance retirements); 20 allows two a day with room and costs
  # at most ~20 h; beyond that the fault is systematic, and the run is better stopped than retried.
  max_failures: 20
finetune:  # marepo_S, in the driver (on the head's GPU)
  device: auto
evaluate:  # in the driver (on the head's GPU)
  device: auto
