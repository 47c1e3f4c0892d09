<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sscc:0614141.1234567890 - flat case, 140 x 110 x 45 mm, written with a multiplier M -->
<PML>
  <EPC>3114257BF4499602D2000000</EPC>
  <VAL LABEL="LENGTH" M="10" UNIT="mm">14</VAL>
  <VAL LABEL="WIDTH" M="10" UNIT="mm">11</VAL>
  <VAL LABEL="HEIGHT" M="10" UNIT="mm">4.5</VAL>
</PML>
