"""flowpro-data: intervention-and-rollback robot logs to LeRobot datasets, preference pairs and RPRO.

The stages run in one direction, and each one reads and writes files (the contracts are in
datasets/README.md; the formulas and their sources are in docs/method.md):

1. record or simulate: ``recorder`` writes contract-1 MCAP logs from a robot's control loop; ``sim`` is the
   built-in bimanual SO-101 simulator that writes the same logs (``flowpro-sim-record``).
2. ingest: ``ingest`` turns logs (MCAP, ROS 2 bags) into a LeRobot v3.0 dataset with intervention labels,
   contract 2 (``flowpro-ingest``).
3. import: ``ingest.from_lerobot`` turns a LeRobot dataset that already marks operator takeovers (lerobot's
   DAgger, HIL-SERL) into the same contract-2 dataset (``flowpro-ingest --from-lerobot``).
4. build pairs: ``pairs`` aligns each failed state to the correction and builds the training tuples,
   contract 3 (``flowpro-build-pairs``); ``kinematics`` and ``recipe`` give it the robot.
5. view: ``view`` shows a pair and an episode in Rerun (``flowpro-view``).
6. train: ``train`` fine-tunes a flow-matching policy on the tuples (SFT, DAgger, DPO, PRO, RPRO), offline
   or round after round in the simulator (``flowpro-train``).
7. fpo: ``fpo`` refines a flow policy online with FPO, or with its Gaussian PPO baseline (``flowpro-fpo``).
"""

__version__ = "0.1.0"
