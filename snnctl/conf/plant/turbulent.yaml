# "Turbulence" on: Poisson velocity impulses at the spec's rate and size.
defaults:
  - /schema/plant/plate@_here_
  - _self_
turbulence_rate_hz: 0.5
turbulence_std_m_s: 0.05
