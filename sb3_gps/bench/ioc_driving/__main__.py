"""``python -m sb3_gps.bench.ioc_driving [options]``: the driving experiment's command (:func:`.experiment.main`)."""

from sb3_gps.bench.ioc_driving.experiment import main

if __name__ == "__main__":
    main()
