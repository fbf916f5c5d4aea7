"""Data synthesis and training of the shipped networks: procedural objects, grasp and reach synthesis, trainers."""
