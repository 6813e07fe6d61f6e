"""Check-time analysis (NumPy; not part of the build): does hubness reduction (CSLS, as in
cross-lingual word retrieval) help retrieval on the generalisation benchmark?
  python3 scripts/csls_check.py RUN_DIR TRAIN_SEQ...   (RUN_DIR of scripts/generalise.sh, with
  emb/<seq>.<modality>.emb.safetensors for the held-out drives and the named training drives)
Each database item's similarity is lowered by its mean similarity to its k nearest items of a
bank: the query set itself ("self", transductive: all queries at once) or embeddings of
training drives ("bank"). Prints R@1 at 20 m per pair and direction. Ground axes: x, y
(KITTI-360 poses).
"""
import json, struct, sys, numpy as np
def load(p):
    b=open(p,'rb').read(); n=struct.unpack('<Q',b[:8])[0]; h=json.loads(b[8:8+n]); base=8+n; out={}
    for k,v in h.items():
        if k=='__metadata__': continue
        dt={'F32':np.float32,'F64':np.float64,'I64':np.int64,'U64':np.uint64,'I32':np.int32}[v['dtype']]
        a,e=v['data_offsets']; out[k]=np.frombuffer(b[base+a:base+e],dtype=dt).reshape(v['shape'])
    return out
R=sys.argv[1]
def E(s,m): return load(f"{R}/emb/{s}.{m}.emb.safetensors")
def recall1(S, qpos, dpos):
    top=S.argmax(1); d=np.linalg.norm((qpos[:, [0,1]]-dpos[top][:, [0,1]]),axis=1); return (d<=20).mean()
def rk(S,k):  # mean of top-k similarities along rows
    return np.sort(S,axis=1)[:,-k:].mean(1)
banks={m: np.concatenate([E(s,m)['embeddings'] for s in sys.argv[2:]]) for m in ('camera','lidar')}
for q,d in [(30,30),(31,31),(40,30),(41,31)]:
    for qm,dm in [('camera','lidar'),('lidar','camera')]:
        Q,D=E(q,qm),E(d,dm); S=Q['embeddings']@D['embeddings'].T
        base=recall1(S,Q['position'],D['position'])
        res=[f"{q}->{d} {qm[0]}->{dm[0]} base {base:.3f}"]
        for k in (5,10):
            # CSLS with the query set itself as the bank (transductive)
            r=rk(S.T,k); res.append(f"self k{k} {recall1(S-r[None,:]/1,Q['position'],D['position']):.3f}")
            # with a bank of training-town queries
            B=banks[qm]@D['embeddings'].T; r=rk(B.T,k); res.append(f"bank k{k} {recall1(S-r[None,:],Q['position'],D['position']):.3f}")
        print('  '.join(res))
