# ruff: noqa
# One-off analysis script of clients/sim/results/vla_bb (run with .venv/bin/python from the repository root).
import sys, numpy as np, torch
torch.set_num_threads(1)
from ata_sim.policy import load_policy, preprocess_image, state_vector, tokenize
from ata_sim.env import TabletopEnv
from ata_sim.spec import load_suite
m,_=load_policy(sys.argv[1]); cfg=m.cfg
suite=sys.argv[2] if len(sys.argv)>2 else "clean"
ok=0; n=int(sys.argv[3]) if len(sys.argv)>3 else 10
with TabletopEnv(load_suite(suite), image_size=64) as env:
    for s in range(n):
        obs=env.reset(1000000+s); done=False
        while not done:
            x=torch.from_numpy(preprocess_image(obs.image,cfg))[None]
            ids=torch.from_numpy(tokenize(obs.instruction,64))[None]
            st=torch.from_numpy(state_vector(obs.eef_pos,obs.gripper))[None]
            with torch.no_grad(): a,_=m(x,ids,st)
            for k in range(2):
                obs,done,info=env.step(a[0,k].numpy().astype(np.float32))
                if done: break
        ok+=info["success"]; print(s, info["success"], info["step"], info["lifted"], flush=True)
print("success", ok, "/", n)
