"""Online cooperative MARL trainers for the behaviour policies of the datasets: HAPPO / MAPPO
(:mod:`omiga.behaviour.ppo`) and MATD3 (:mod:`omiga.behaviour.matd3`), with shared pieces in
:mod:`omiga.behaviour.common`."""
