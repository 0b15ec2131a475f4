from experiments.rlhf.pipeline import main

main()
