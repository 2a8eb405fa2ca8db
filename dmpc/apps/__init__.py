"""Applications built on the engine: collect, train, train-reward, finetune, evaluate, planner assembly."""
