# What relocd did before the relocalisation rule (issue 15): the paper's candidate rule alone
# (an absolute cosine threshold with three agreeing queries), a world joins another on the first
# verified loop however little of the scene it rests on, and the geometric check as it was (60
# PnP inliers, no guided search, no turned views, no depth discount in PnP, no view
# agreement). With `relocd eval viewpoint --params params/paper_policy.yaml` it gives the
# "before" column of docs/viewpoint.md. Every other parameter keeps its default (params/default.yaml).
place_recognition:
  reloc_candidates: 0
geometry:
  min_pnp_inliers: 60
  guided_min_inliers: 0
  min_view_agreement: 0.0
  turn_yaw_deg: 0.0
  turn_yaw_inner_deg: 0.0
  pnp_disparity_sigma_px: 0.0
pose_graph:
  merge_min_loops: 1
  merge_min_support_m: 0.0
