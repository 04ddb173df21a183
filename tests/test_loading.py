"""What loading refuses, each in one line naming the bad value, file or variable: configs too
large to build, checkpoints with non-finite weights or bad statistics, devices this machine
lacks, damaged files, observations of the wrong shape and half-set torchrun variables."""

import pickle
import resource
import time

import numpy as np
import pytest
import torch
from tiny_policies import TINY, image_stats, low_dim_stats

import dp_tutorial.policy as policy_module
from dp_tutorial.distributed import Processes, is_main_process, start_processes
from dp_tutorial.files import CorruptFileError
from dp_tutorial.policy import DiffusionPolicy, PolicyConfig, read_checkpoint


@pytest.fixture
def saved(keypoint_policy, tmp_path):
    """A good checkpoint (raw and EMA weights) and its contents, to damage one part of."""
    path = keypoint_policy.save(tmp_path / "policy.pt", ema_model=keypoint_policy)
    return path, torch.load(path, weights_only=True)


def _no_network(*args, **kwargs):
    raise AssertionError("a network was built from a config that should have been refused")


class TestConfigBounds:
    @pytest.mark.parametrize(("setting", "message"), [
        ({"down_dims": [16, 10**6]}, r"down_dims=\(16, 1000000\) \(expected 1-6 ints in"),
        ({"pred_horizon": 10**9}, r"pred_horizon=1000000000 \(expected an int in \[1, 1024\]"),
        ({"n_emb": 10**7, "network": "transformer"}, r"n_emb=10000000 \(expected an int in"),
        ({"num_train_timesteps": 10**9}, r"num_train_timesteps=1000000000"),
    ])
    def test_a_huge_size_in_a_checkpoint_is_refused_before_any_allocation(
            self, saved, monkeypatch, setting, message):
        path, checkpoint = saved
        checkpoint["config"].update(setting)  # a config dict, as a checkpoint carries it
        torch.save(checkpoint, path)
        monkeypatch.setattr(policy_module, "build_noise_net", _no_network)
        started = time.perf_counter()
        with pytest.raises(ValueError, match=message) as error:
            DiffusionPolicy.load(path)
        assert time.perf_counter() - started < 2.0
        assert str(path) in str(error.value) and "\n" not in str(error.value)

    def test_sizes_each_in_bounds_but_too_large_together_are_refused_unbuilt(self, saved):
        path, checkpoint = saved
        checkpoint["config"].update(down_dims=[4096] * 3, diffusion_step_embed_dim=256)
        torch.save(checkpoint, path)
        peak, started = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter()
        with pytest.raises(ValueError, match=r"build a unet of 2,5\d\d,\d{3},\d{3} parameters .*"
                                             r"down_dims=\(4096, 4096, 4096\)") as error:
            DiffusionPolicy.load(path)  # counted on the meta device: 10 GB never allocated
        assert time.perf_counter() - started < 2.0 and str(path) in str(error.value)
        assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 500_000  # KiB

    @pytest.mark.parametrize(("setting", "message"), [
        ({"kernel_size": True}, r"kernel_size=True \(expected an int"),
        ({"obs_horizon": 2.0}, r"obs_horizon=2.0 \(expected an int"),
        ({"down_dims": (16.5, 32)}, r"down_dims=\(16.5, 32\)"),
        ({"init_noise_scale": float("inf")}, "init_noise_scale=inf"),
        ({"crop_shape": (84,)}, r"crop_shape=\(84,\) \(expected 2 ints"),
        ({"down_dims": (20, 40)}, r"down_dims=\(20, 40\) must be multiples of n_groups=8"),
        ({"kernel_size": 4}, "kernel_size=4 must be odd"),
        ({"obs_type": "image", "crop_shape": (100, 84)}, r"crop_shape=\(100, 84\) must fit"),
    ])
    def test_wrong_types_and_settings_that_do_not_fit_each_other_are_named(self, setting,
                                                                          message):
        with pytest.raises(ValueError, match=message):
            PolicyConfig.from_dict({**TINY, **setting})

    def test_the_paper_sizes_pass(self):
        image = PolicyConfig(obs_type="image", down_dims=(512, 1024, 2048),
                             diffusion_step_embed_dim=128, crop_shape=(84, 84),
                             num_inference_steps=100)
        assert image.down_dims == (512, 1024, 2048)
        PolicyConfig(network="transformer", n_layer=8, n_head=4, n_emb=768)


class TestCheckpointContents:
    @pytest.mark.parametrize(("key", "which"), [("model", "raw"), ("ema_model", "EMA")])
    def test_non_finite_weights_are_refused_naming_the_tensor(self, saved, key, which):
        path, checkpoint = saved
        name = "noise_pred_net.final_conv.1.bias"
        bad = checkpoint[key][name].clone()  # raw and EMA share storage: damage one only
        bad[0] = float("nan") if key == "model" else float("inf")
        checkpoint[key][name] = bad
        torch.save(checkpoint, path)
        for load in (read_checkpoint, DiffusionPolicy.load):
            with pytest.raises(ValueError, match=rf"its {which} weights \('{key}'\) hold NaN or "
                                                 rf"infinite values, first in '{name}'") as error:
                load(path)
            assert str(path) in str(error.value)

    @pytest.mark.parametrize(("stats", "message"), [
        ({"action": {"min": [500.0, 10.0], "max": [10.0, 500.0]}},
         r"action: min\[0\]=500.0 > max\[0\]=10.0; expected min <= max"),
        ({"action": {"min": "ten", "max": [500.0, 500.0]}},
         r"action\['min'\]='ten' is not an array of numbers"),
        ({"obs": {"min": [0.0] * 20, "max": [512.0] * 19 + [float("nan")]}},
         r"obs\['max'\] must be 20 finite numbers"),
    ])
    def test_a_bad_statistics_entry_is_refused(self, saved, stats, message):
        path, checkpoint = saved
        checkpoint["stats"].update(stats)
        torch.save(checkpoint, path)
        with pytest.raises(ValueError, match=message) as error:
            DiffusionPolicy.load(path)
        assert str(error.value).startswith(f"{path}: its statistics")
        with pytest.raises(ValueError, match=message):  # given directly, too
            DiffusionPolicy(PolicyConfig(obs_type="keypoints", **TINY),
                            {**low_dim_stats(20), **stats})

    def test_a_device_this_machine_lacks_is_named_not_called_unreadable(self, saved,
                                                                        monkeypatch):
        path, _ = saved
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        with pytest.raises(ValueError, match="CUDA is not available on this machine; load "
                                             "with map_location='cpu'") as error:
            DiffusionPolicy.load(path, map_location="cuda")
        assert not isinstance(error.value, CorruptFileError) and str(path) in str(error.value)
        with pytest.raises(ValueError, match="map_location='tpu0': expected a device such as"):
            read_checkpoint(path, map_location="tpu0")

    @pytest.mark.parametrize(("damage", "reason"), [
        (lambda raw: b"", "it is empty"),
        (lambda raw: raw[: len(raw) // 2], "truncated or damaged torch archive"),
        (lambda raw: b"not a checkpoint\n", "it is a text file"),
        (lambda raw: pickle.dumps({"config": {}}, protocol=2), "plain pickle"),
    ])
    def test_a_damaged_file_is_one_line_naming_it(self, saved, damage, reason):
        path, _ = saved
        path.write_bytes(damage(path.read_bytes()))
        with pytest.raises(CorruptFileError, match=reason) as error:
            DiffusionPolicy.load(path)
        assert str(path) in str(error.value) and "\n" not in str(error.value)


class TestObservationShapes:
    def test_select_action_names_the_shape_the_caller_passed(self, keypoint_policy):
        keypoint_policy.reset()
        with pytest.raises(ValueError, match=r"'obs' has shape \(19,\); expected \(20,\) for "
                                             r"one observation") as error:
            keypoint_policy.select_action(np.zeros(19, np.float32))
        assert "(1, 2, 19)" not in str(error.value)  # the stacking select_action does inside
        with pytest.raises(ValueError, match=r"shape \(2, 20\); expected \(20,\)"):
            keypoint_policy.select_action(np.zeros((2, 20), np.float32))  # a history, not one

    def test_select_action_names_an_image_of_the_wrong_size(self):
        policy = DiffusionPolicy(PolicyConfig(obs_type="image", **TINY), image_stats()).eval()
        obs = {"image": np.zeros((3, 64, 64), np.float32), "agent_pos": np.zeros(2, np.float32)}
        with pytest.raises(ValueError, match=r"'image' has shape \(3, 64, 64\); expected "
                                             r"\(3, 96, 96\) for one observation"):
            policy.select_action(obs)


class TestTorchrunVariables:
    NAMES = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")

    @pytest.mark.parametrize(("env", "message"), [
        ({"WORLD_SIZE": "2"}, "WORLD_SIZE='2' set but RANK, LOCAL_RANK missing: torchrun sets"),
        ({"RANK": "1"}, "RANK='1' set but WORLD_SIZE, LOCAL_RANK missing"),
        ({"RANK": "one", "WORLD_SIZE": "2", "LOCAL_RANK": "0"},
         "RANK must be whole numbers .* got RANK='one'"),
        ({"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"},
         "out of range: .*; expected 0 <= LOCAL_RANK <= RANK < WORLD_SIZE"),
        ({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0"},
         "set but MASTER_ADDR, MASTER_PORT missing"),
    ])
    def test_half_set_or_bad_variables_are_one_line(self, monkeypatch, env, message):
        for name in self.NAMES:
            monkeypatch.delenv(name, raising=False)
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        with pytest.raises(ValueError, match=message) as error:
            start_processes("cpu")
        assert "\n" not in str(error.value)
        assert is_main_process()  # the lone process says why it stops, whatever its RANK

    def test_one_process_with_or_without_torchrun(self, monkeypatch):
        for name in self.NAMES:
            monkeypatch.delenv(name, raising=False)
        assert start_processes("cpu") == (Processes(), torch.device("cpu"))
        for name, value in zip(self.NAMES[:3], ("0", "1", "0"), strict=True):
            monkeypatch.setenv(name, value)  # torchrun --nproc_per_node 1
        assert start_processes("cpu") == (Processes(), torch.device("cpu"))
