"""Tests of the data-making libraries (datagen/) and of the stage that runs each, on fixture inputs."""
