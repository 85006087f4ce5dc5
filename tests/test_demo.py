import pytest

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.demo import main


@pytest.mark.timeout(300)
def test_demo_trains_evaluates_and_saves(tmp_path, capsys):
    main(
        [
            "--steps",
            "60",
            "--learning-starts",
            "40",
            "--batch-size",
            "4",
            "--eval-episodes",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    assert "(9, 84, 84) uint8" in out
    assert "evaluation before training over 1 episodes of 500 agent steps" in out
    assert "evaluation after training over 1 episodes of 500 agent steps" in out
    model = VSimbaSAC.load(tmp_path / "vsimba_sac.zip")
    assert model.num_timesteps == 60
    assert any((tmp_path / "tb").iterdir())
