"""`python -m evadrive.train_critic`: the gather critic's training (evadrive.train.critic)."""
from evadrive.train.critic import main

if __name__ == "__main__":
    main()
