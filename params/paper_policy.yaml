# The paper's candidate rule alone: an absolute cosine threshold with three agreeing queries,
# and a world joins another on the first verified loop. This is how relocd recovered kidnaps
# before the relocalisation rule; `relocd eval viewpoint --params params/paper_policy.yaml`
# gives the "before" column of docs/viewpoint.md. Every other parameter keeps its default
# (params/default.yaml).
place_recognition:
  reloc_candidates: 0
pose_graph:
  merge_min_loops: 1

geometry:
  min_view_agreement: 0.0
